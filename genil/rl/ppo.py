"""Building Stable-Baselines3 PPO and its progress line.

Shared by the demonstrators (:mod:`genil.demos.training`) and the policy stage
(:mod:`genil.rl.policy_training`). Every PPO is built by :func:`make_ppo` (on the
selected device, :mod:`genil.infra.devices`), and every PPO progress line goes
through :class:`genil.infra.progress.Progress`.
"""

from __future__ import annotations

from genil.configuration.config import PPOConfig
from genil.core.tasks import Task
from genil.infra.devices import selected_device
from genil.infra.progress import Log, Progress


def ppo_class(ppo: PPOConfig):
    """The PPO class of ``ppo.backend``: SB3's ``PPO`` or :class:`genil.rl.ppo_numpy.NumpyPPO` (a subclass)."""
    if ppo.backend == "numpy":
        from genil.rl.ppo_numpy import NumpyPPO

        return NumpyPPO
    from stable_baselines3 import PPO

    return PPO


def ppo_device(ppo: PPOConfig) -> str:
    """Where a PPO of ``ppo`` computes: the selected device, but always the CPU for the numpy backend."""
    return "cpu" if ppo.backend == "numpy" else selected_device()


def make_ppo(task: Task, venv, ppo: PPOConfig, seed: int):
    """A PPO of ``ppo.backend`` on ``venv`` with the task's policy kind, on :func:`ppo_device`; its CNN's
    weights channels-last with ``ppo.channels_last`` (the optimiser keeps the same parameter objects)."""
    model = ppo_class(ppo)(
        "CnnPolicy" if task.domain == "atari" else "MlpPolicy",
        venv,
        n_steps=ppo.n_steps,
        batch_size=ppo.batch_size,
        n_epochs=ppo.n_epochs,
        learning_rate=ppo.learning_rate,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        clip_range=ppo.clip_range,
        ent_coef=ppo.ent_coef,
        policy_kwargs=None if task.domain == "atari" else {"log_std_init": ppo.log_std_init},
        seed=seed,
        device=ppo_device(ppo),
        verbose=0,
    )
    if ppo.channels_last:
        import torch

        model.policy.to(memory_format=torch.channels_last)
    return model


def progress_callback(what: str, total_updates: int, log: Log, steps_per_update: int | None = None):
    """An SB3 callback that logs progress (a :class:`~genil.infra.progress.Progress` line) after each PPO update."""
    from stable_baselines3.common.callbacks import BaseCallback

    class UpdateCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollouts = 0
            self.progress = Progress(what, total_updates, log, unit="updates", steps_per_unit=steps_per_update)

        def _on_rollout_start(self) -> None:
            # Rollout k+1 starts right after update k.
            if self.rollouts:
                self.progress.update(self.rollouts)
            self.rollouts += 1

        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            self.progress.update(self.rollouts, force=True)

    return UpdateCallback()
