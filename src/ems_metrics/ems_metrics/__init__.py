"""Forecast metrics (MAE, MAC, ES, SDC) and the CityLearn 2022 district KPIs."""
