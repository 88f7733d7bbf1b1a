"""The algorithm and its data: tasks, trajectories and demo sets, the genetic algorithm, ranked snippets, reward
learning, behaviour cloning, extrapolation metrics. Builds on infra and estimators.
"""
