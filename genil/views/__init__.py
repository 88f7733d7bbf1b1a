"""Views regenerated from the tidy tables: comparison reports, the leaderboard, the paired tables, the planner
and the pre-specified analysis plan. Builds on configuration, core, estimators and infra; never on pipeline or
methods.
"""
