"""Forecasts of uncontrollable net load: per-lead LightGBM + least-squares models, scenarios."""
