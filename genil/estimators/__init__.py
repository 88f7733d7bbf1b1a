"""Pure statistics functions (IQM, bootstrap intervals, seed-level tests, estimators for seeds nested in
demonstrators, the paired comparison); docstrings state array shapes. Builds on infra only.
"""
