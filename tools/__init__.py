"""Maintainer tools run from a checkout: the CI guard's measurements (regression_guard) and their refresh
(refresh_floors). Not installed with the package."""
