"""Reward learning: reward nets, the T-REX pairwise loss and its trainer (see docs/design.md).

A reward net ``r_theta(s)`` maps one state to a scalar; a snippet's predicted
return is the sum of ``r_theta`` over its states, and the loss over a ranked
pair is the Bradley-Terry / softmax cross-entropy over the two returns.

Modules, one job each:

* :mod:`genil.core.reward.config`: :class:`RewardConfig`, the reward-learning settings.
* :mod:`genil.core.reward.nets`: the MLP (MuJoCo) and CNN (Atari) reward nets.
* :mod:`genil.core.reward.model`: :class:`RewardModel`, the ensemble, and its file format.
* :mod:`genil.core.reward.engine`: the T-REX loss and the distinct-state gradient engine.
* :mod:`genil.core.reward.training`: :func:`train_reward`, the per-member training loop.

Import each name from its module (the package itself imports nothing, so the config layer can read
:class:`~genil.core.reward.config.RewardConfig` without importing torch).
"""
