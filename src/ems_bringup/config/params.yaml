# Every standard key at its default, as ems_core/settings.py's params_yaml() writes it.
# The same file serves `ems run --config` and every node's --params-file.
/**:
  ros__parameters:
    # site folder (docs/site-format.md); empty: the CityLearn phase
    site: ""
    # CityLearn 2022 phase: 1, 2, 3 or all (when site is empty)
    phase: "3"
    # comma-separated building ids, e.g. 11,12; empty: all of the phase
    buildings: ""
    # tile the buildings to this many, each copy perturbed and seeded by seed (ems_site.district); 0: the buildings as they are (>= 0)
    district: 0
    # first step of the run (uncontrolled, as in CityLearn); 24h: in hours [steps] (>= 0)
    start_step: 0
    # steps simulated (hours at 60-min steps); 168h: in hours [steps] (>= 2)
    hours: 8760
    # seed of every random draw (training, scenarios) (>= 0)
    seed: 0
    # start a new bag file past this size; 0: one file [MB] (>= 0)
    bag_split_mb: 0.0
    # graph mode: the simulated community announces each step's measured load, solar and weather a step ahead, so the next forecast is made while the optimiser solves
    lookahead: true
    # forecast revision period [steps] (>= 1)
    v_f: 1
    # what the forecaster issues (one of point, scenarios, perfect, replay)
    forecast: "point"
    # scenario generator (forecast=scenarios); gaussian_proportional is the study's (one of gaussian_proportional, residual_trajectories, perfect)
    generator: "gaussian_proportional"
    # equiprobable scenarios per forecast (forecast=scenarios) (>= 1)
    n_scenarios: 75
    # each scenario's deviation from the point forecast, scaled by this (forecast=scenarios; 1: as the generator draws it) (>= 0)
    scenario_spread: 1.0
    # trained forecaster; empty: the cached default
    model_path: ""
    # stability-aware revision: weight of the previous issue at the last lead; 0: off (>= 0; < 1)
    revision_blend: 0.0
    # forecast=replay: issue the forecasts recorded in this bag
    replay_bag: ""
    # online correction: weight per day of each building's running residual per lead and time of day (chosen on phase 2 by ems tune); 0: off (>= 0; <= 1)
    residual_rate: 0.01
    # online correction: latest lead-1 errors each building regresses on; 0: off (>= 0)
    recent_lags: 3
    # online correction: forgetting factor per step of that regression (> 0; <= 1)
    recent_forget: 0.999
    # online correction: ridge of that regression (chosen on phase 2 by ems tune) [kWh^2] (> 0)
    recent_ridge_kwh2: 10.0
    # re-optimisation (commitment) period, <= v_f and <= horizon [steps] (>= 1)
    v_o: 1
    # optimiser horizon H; 24h: in hours [steps] (>= 1)
    horizon: 24
    # ramping term in the objective (lambda 0.5, else 0)
    switching_costs: true
    # FHC solver: piqp or ipopt (CasADi), ipm (structured interior point, for scenarios and large districts; no peak term), or auto (ipm where it is the faster, else piqp) (one of auto, piqp, ipopt, ipm)
    solver: "auto"
    # one-way efficiency the FHC plans with (sqrt 0.83: CityLearn's below 30 % of rated power); 0: the square root of the community's round trip (>= 0; <= 1)
    model_efficiency: 0.9110434
    # scenarios each solve plans with, selected from the forecast's (fast forward selection, weights moved to the nearest kept); 0: all (>= 0)
    plan_scenarios: 0
    # value of the energy left at the horizon's end, as a fraction of an average hour's (0: a hard cut, stored energy worth nothing) (>= 0; <= 1)
    terminal_value: 0.0
    # weight of the FHC's peak term (a new load-factor-window peak, relative); 0: off (>= 0)
    peak_weight: 0.0
    # plant-aware FHC: re-solves with the plan's power-dependent efficiency; 0: off (>= 0)
    plant_iterations: 0
    # a solve slower than this is not applied (the fallback acts); 0: no budget [s] (>= 0)
    solve_budget_s: 0.0
    # lock-step wait for a plan before the fallback [s wall] (> 0)
    plan_timeout_s: 30.0
    # adaptive commitment (v_o = 1): re-solve only when the forecast moved by more; 0: off [kWh] (>= 0)
    adaptive_revision_kwh: 0.0
    # adaptive commitment: ... or when the plan is this old [steps] (>= 1)
    adaptive_max_v: 12
