"""Configuration: the frozen run config and its core sections, presets (per-task tuning as data), typed overrides,
the field listing. Never loads a method (the registry, in methods, adds theirs). Builds on core, estimators and
infra.
"""
