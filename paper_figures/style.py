"""The one plotting style of every figure, display names, and atomic PNG + PDF saving."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)
import seaborn as sns  # noqa: E402

from genil.infra.store import atomic_write  # noqa: E402

METHOD_LABELS = {"genil": "GenIL", "trex": "T-REX", "drex": "D-REX", "bc": "BC", "oracle": "Oracle", "random_reward": "Random reward"}
TASK_LABELS = {
    "halfcheetah": "HalfCheetah", "hopper": "Hopper", "beamrider": "Beamrider",
    "breakout": "Breakout", "spaceinvaders": "Spaceinvaders",
}
PALETTE = sns.color_palette("colorblind")
DEMO_STYLE = dict(color=PALETTE[2], marker="o", label="training demos")
"""Figure 3: the two training demonstrations (green, as in the paper)."""
UNSEEN_STYLE = dict(color=PALETTE[3], marker="^", label="unseen trajectories")
"""Figure 3: held-out checkpoint rollouts (red, as in the paper)."""
DEMO_RANGE_STYLE = dict(color=PALETTE[2], alpha=0.12, linewidth=0, label="demo range (true return)")
"""Figure 3: band of true returns between the bad and the good demo."""
PROBE_STYLES = {
    "probe_zero": dict(color="0.15", marker="x", label="probe: zero actions"),
    "probe_random": dict(color="0.15", marker="+", label="probe: random actions"),
    "probe_alternating": dict(color="0.15", marker="1", label="probe: max-magnitude alternating"),
    "probe_noop": dict(color="0.15", marker="x", label="probe: no-op"),
}
"""Figure 3: reward probes (genil.rl.probes), by points-table role; unfilled black markers."""
RETURN_COLOR = PALETTE[0]
"""Figure 4: mean return and its band (blue, as in the paper)."""
SPREAD_COLOR = PALETTE[3]
"""Figure 4: within-run std across PPO models (red, as in the paper)."""


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def task_label(task: str) -> str:
    return TASK_LABELS.get(task, task)


def apply() -> None:
    """Set the seaborn theme used by every figure."""
    sns.set_theme(context="paper", style="whitegrid", palette=PALETTE, font_scale=1.1)


def save(fig: plt.Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` (150 dpi) and ``stem.pdf`` atomically, close ``fig``; returns both paths.

    The PDF carries no creation date, so the same data gives the same bytes.
    """
    paths = []
    for fmt, metadata in (("png", {"Software": None}), ("pdf", {"CreationDate": None})):
        path = stem.with_suffix(f".{fmt}")
        atomic_write(path, lambda tmp, f=fmt, m=metadata: fig.savefig(tmp, format=f, dpi=150, bbox_inches="tight", metadata=m))
        paths.append(path)
    plt.close(fig)
    return paths
