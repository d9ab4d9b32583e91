# The settings `ems tune` chooses on phase 2 (docs/results.md, "Settings chosen on phase 2"):
# each key's candidates, searched in this order from the params file's values.
# The forecaster's trees were chosen on phase 2 before (docs/decisions.md); these are the rest.
residual_rate: [0.0, 0.01, 0.02, 0.03, 0.05]
recent_lags: [0, 1, 3, 6]
recent_ridge_kwh2: [10.0, 100.0, 1000.0]
model_efficiency: [0.9110434, 0.93, 0.9486833]
