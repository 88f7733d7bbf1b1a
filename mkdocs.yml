# The manual: `.venv/bin/python -m mkdocs serve` (http://127.0.0.1:8000), or build it offline with
# `.venv/bin/python -m mkdocs build --strict -d /tmp/site` (tests/test_docs.py does, and parses every command shown).
site_name: genil-bench
site_description: A reproducible benchmark and ablation harness for GenIL, T-REX, D-REX and BC
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # system fonts: the site needs nothing from the network
  features:
    - content.code.copy
    - navigation.sections
    - toc.follow

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences

# A file under docs/ that is not a page (a figure, a note) is copied as it is, never a warning; a README.md there
# would clash with index.md, so it is left out. A link to a file that does not exist is a warning (strict: an error).
exclude_docs: |
  README.md

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Presets: presets.md
  - Demonstrators and demo sets: demonstrators.md
  - Results: results.md
  - Layout and methods: methods.md
  - Tables, reports and statistics: statistics.md
  - Reproducibility and devices: reproducibility.md
  - Hyper-parameter sweeps: sweeps.md
  - CI guard, benchmarks, reliability: ci-guard.md
  - Many machines: many-machines.md
  - Design notes: design.md
