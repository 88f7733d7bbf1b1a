"""Infrastructure: errors, the content-addressed store, seeding, provenance, progress, devices, config field
checks, tidy tables, Optuna studies and the local database. Imports nothing else of genil.
"""
