# chosen by `ems tune` on phase 2 (score 0.80651, 12 trials: trials.csv beside this file); phase 3 was not run in the search
/**:
  ros__parameters:
    site: ''
    phase: '3'
    buildings: ''
    district: 0
    start_step: 0
    hours: 8760
    seed: 0
    bag_split_mb: 0.0
    v_f: 1
    forecast: point
    generator: gaussian_proportional
    n_scenarios: 75
    model_path: ''
    revision_blend: 0.0
    replay_bag: ''
    residual_rate: 0.01
    recent_lags: 3
    recent_forget: 0.999
    recent_ridge_kwh2: 10.0
    v_o: 1
    horizon: 24
    switching_costs: true
    solver: piqp
    model_efficiency: 0.9110434
    plant_iterations: 0
    solve_budget_s: 0.0
    plan_timeout_s: 30.0
    adaptive_revision_kwh: 0.0
    adaptive_max_v: 12
