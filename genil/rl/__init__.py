"""Reinforcement learning on the tasks: building SB3 PPO (and its NumPy update), rollouts, the learned-reward env,
PPO on a learned reward and its evaluation, reward probes, stored learning curves. Builds on configuration and below.
"""
