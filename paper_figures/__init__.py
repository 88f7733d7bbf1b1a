"""Table 1 and Figures 3, 4 and 5 of the GenIL paper, regenerated from the tidy results tables.

``python -m paper_figures table1|figure3|figure4|all --preset P`` writes into
``paper_figures/<preset>/``; every file names its preset. The paper's own
Table 1 numbers live in :mod:`paper_figures.literature`, labelled as
published values and kept apart from everything measured here.
"""
