"""The SB3 glue: PPO progress lines go through genil.infra.progress, one per update and one at the end."""

import itertools
from types import SimpleNamespace

import genil.infra.progress as progress
from genil.rl.ppo import progress_callback


def test_progress_callback_logs_each_update_once_and_the_end_once(monkeypatch):
    clock = itertools.count(step=10.0)  # 10 s per reading: every update is due for a line
    monkeypatch.setattr(progress, "time", SimpleNamespace(perf_counter=lambda: next(clock)))
    lines: list[str] = []
    callback = progress_callback("PPO hopper", 3, lines.append, steps_per_update=64)
    for _ in range(3):
        callback.on_rollout_start()  # rollout k + 1 starts right after update k
    callback.on_training_end()
    assert [line.split(" (")[0] for line in lines] == [f"PPO hopper: {k}/3 updates" for k in (1, 2, 3)]
    assert lines[-1].startswith("PPO hopper: 3/3 updates (100%)") and "env steps/s" in lines[-1]
