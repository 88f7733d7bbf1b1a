"""Demonstrators and their demo sets: training and recording, the demonstrators table and report, demo sets
imported from outside, exported and archived. Builds on rl and below.
"""
