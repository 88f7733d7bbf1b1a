"""Runs: one run's spec and cache key, its cached stages (fit, extrapolation, policy), the runner, its result rows,
and the grid of many runs (one process, a worker pool, or workers sharing a study). Builds on every layer below.
"""

STAGES = ("extrapolation", "policy", "all")
"""How far a run goes: its extrapolation metrics, its policy stage, or both (here, so parsing a command line
loads no stage code)."""
