"""Configuration: the method registry, presets, the frozen run config and its overrides, variants, shared
command-line arguments. Builds on core, estimators and infra.
"""
