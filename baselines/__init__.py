"""Baselines behind GenIL's Method interface: T-REX, D-REX and BC."""
