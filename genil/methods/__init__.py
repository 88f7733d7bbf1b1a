"""The Method interface and the shared reward learner (base), GenIL itself (genil), and the registry that names
every method and completes the config with their sections. Builds on rl and below.
"""
