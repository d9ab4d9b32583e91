"""Simulated community: CityLearn 2022 data, CityLearn 1.8.0 battery physics, lock-step clock,
MCAP log.
"""
