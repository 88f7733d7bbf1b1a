# One-command set-up and runs. The virtual environment lives in .venv/.
# TORCH_SPEC picks the torch build installed first (the CPU build by default);
# GPU users: make TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cu124" smoke
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= smoke
TASK ?= halfcheetah
METHODS ?=  # empty: every registered method but the calibration rows (python -m genil grid's default)
SEEDS ?= 0

.PHONY: install smoke test test-all bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

## The main job on its embedded default: the smoke preset on HalfCheetah, every method, end to end.
## Its tables and leaderboard go to results/$(PRESET)/ (results/smoke/ is git-ignored: the checkout stays clean).
smoke: $(STAMP)
	$(PY) -m genil grid --tasks $(TASK) $(if $(strip $(METHODS)),--methods $(METHODS)) --seeds $(SEEDS) --preset $(PRESET) --stage all
	$(PY) -m genil leaderboard --preset $(PRESET)

## The default test suite (slow tests excluded); under 10 minutes on 2 cores.
test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m ""

bench: $(STAMP)
	$(PY) -m pytest benchmarks --benchmark-only --benchmark-autosave -q

lint: $(STAMP)
	$(PY) -m ruff check genil baselines ablations paper_figures tests benchmarks tools

clean:
	rm -rf $(VENV) .pytest_cache .benchmarks
