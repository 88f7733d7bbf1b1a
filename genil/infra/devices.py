"""Where torch computes: one setting, ``--device auto|cpu|cuda`` (or ``$GENIL_DEVICE``), for every stage.

The selected device runs reward learning (:func:`genil.core.reward.training.train_reward`), the learned-reward pass
of the policy stage (:meth:`genil.core.reward.model.RewardModel.member_rewards` on a model moved there), every
PPO (:func:`genil.rl.ppo.make_ppo`: demonstrators and the policy stage), the loading of saved PPO
models (demonstrator rollouts, :meth:`genil.rl.policy_training.TrainedPolicy.load`) and BC training
(:func:`genil.core.cloning.train_bc`). Models come back to the CPU when training ends, so saved files,
the extrapolation stage and single-observation acting do not depend on it. ``auto`` (the default)
is ``cuda`` where torch sees a CUDA GPU, else ``cpu``; ``cuda`` without one is an error.

The device is an execution setting, like the torch threads: recorded beside every run (``device``
in ``config.json``, ``hardware`` in ``environment.json``) and on every tidy row (the ``device``
column), never part of a run key, so a run has one cache directory whatever computed it. Its
numbers do depend on it, as they depend on the CPU model (see docs/reproducibility.md, "What reproduces where").
On the CPU nothing moves: every tensor stays where it was made.

The setting lives in the environment variable :data:`DEVICE_VARIABLE` (the command line's
``--device`` sets it), so the worker processes of a grid inherit it.
"""

from __future__ import annotations

import os

from genil.infra.errors import GenilError, unknown_name

DEVICES = ("auto", "cpu", "cuda")
DEVICE_VARIABLE = "GENIL_DEVICE"


def device_setting() -> str:
    """The requested setting: ``$GENIL_DEVICE``, ``auto`` when unset; a GenilError when it is no device."""
    setting = os.environ.get(DEVICE_VARIABLE, "auto")
    if setting not in DEVICES:
        raise GenilError(f"${DEVICE_VARIABLE}: " + unknown_name("device", setting, DEVICES))
    return setting


def resolve_device(setting: str) -> str:
    """``cpu`` or ``cuda`` for a setting of :data:`DEVICES`; GenilError for ``cuda`` where torch sees no GPU."""
    if setting not in DEVICES:
        raise GenilError(unknown_name("device", setting, DEVICES))
    import torch

    available = torch.cuda.is_available()
    if setting == "cuda" and not available:
        build = f"built for CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise GenilError(f"--device cuda (or ${DEVICE_VARIABLE}=cuda): torch {torch.__version__} ({build}) sees no "
                         "CUDA GPU; use --device cpu or auto, or install a CUDA build of torch on a machine with "
                         "an NVIDIA GPU and its driver")
    if setting == "auto":
        return "cuda" if available else "cpu"
    return setting


def select_device(setting: str | None = None) -> str:
    """Make ``setting`` (None: keep ``$GENIL_DEVICE``) this process's and its workers' device; returns it resolved."""
    if setting is not None:
        os.environ[DEVICE_VARIABLE] = setting
    return resolve_device(device_setting())


def selected_device() -> str:
    """The device torch computes on now: ``cpu`` or ``cuda``."""
    return resolve_device(device_setting())


def describe_device(device: str) -> str:
    """``cpu``, or ``cuda`` with the GPU's name (e.g. ``cuda (NVIDIA H100 80GB HBM3)``): the tidy rows' ``device``."""
    if device != "cuda":
        return device
    import torch

    return f"cuda ({torch.cuda.get_device_name(torch.cuda.current_device())})"
