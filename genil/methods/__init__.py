"""The Method interface and the shared reward learner (base), and GenIL itself (genil). Builds on configuration
and below.
"""
