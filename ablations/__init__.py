"""Ablations of GenIL's hyper-parameters: ``python -m ablations.<name>`` (e.g. ``ablations.sweep``, the Optuna study)."""
