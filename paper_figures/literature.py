"""LITERATURE VALUES: Table 1 of the GenIL paper, as published (not measured by this harness).

Copied digit for digit from the paper's LaTeX source (table ``table_pp``; the
table is committed verbatim, with its citation, as ``tests/data/paper_table1.tex``,
and ``tests/test_paper_figures.py`` checks these values against it):
true return of the learned policies, average and standard deviation over
"20 trials with different random seeds" (five PPO models per trial). They are
printed only in a separate, labelled block next to the measured Table 1,
never in a measured column.
"""

from __future__ import annotations

SOURCE = (
    "GenIL paper, Table 1 (label table_pp): policy performance, average and std of the true return "
    "over 20 trials with different random seeds"
)

TABLE1: dict[str, dict[str, tuple[float, float]]] = {
    # task: {method: (Avg, Std)}
    "halfcheetah": {"genil": (1765.9, 383.7), "trex": (1397.3, 408.7), "drex": (378.4, 542.1), "bc": (-364.3, 2.0)},
    "hopper": {"genil": (1693.0, 657.3), "trex": (1342.1, 473.8), "drex": (482.1, 315.2), "bc": (800.6, 30.9)},
    "beamrider": {"genil": (927.6, 647.2), "trex": (825.4, 265.5), "drex": (843.7, 176.3), "bc": (477.2, 155.5)},
    "breakout": {"genil": (17.5, 6.3), "trex": (14.1, 5.9), "drex": (11.8, 2.9), "bc": (2.1, 4.1)},
    "spaceinvaders": {"genil": (478.1, 192.5), "trex": (364.3, 151.2), "drex": (299.3, 87.6), "bc": (127.3, 85.4)},
}
"""Published Table 1: ``TABLE1[task][method] == (average, std)`` of the true return."""
