"""Runs: demonstrators and demo sets, imports and exports, SB3 rollouts, PPO on a learned reward, probes, cached
stages, one run (runner) and many (grid). Builds on methods and below.
"""
