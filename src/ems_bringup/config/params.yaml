# One params file for every node of the EMS graph and for the `ems` command (DESIGN.md section 6).
# Keys below are the standard `--set` keys; node-specific paths are filled in by `ems run`.
/**:
  ros__parameters:
    phase: "3"                 # CityLearn 2022 phase: 1, 2, 3 or all
    buildings: ""              # comma-separated ids, e.g. "11,12"; empty = all of the phase
    start_step: 0              # first hour of the run (an uncontrolled hour, as in CityLearn)
    hours: 8760                # hours simulated
    v_f: 1                     # forecast revision period [h]
    v_o: 1                     # re-optimisation period [h], v_o <= v_f
    horizon: 24                # optimiser horizon H [h]
    forecast: "point"          # point | scenarios | perfect | replay
    generator: "gaussian_proportional"  # with forecast=scenarios: gaussian_proportional (the study's) | residual_trajectories | perfect
    n_scenarios: 75            # N equiprobable scenarios (forecast=scenarios)
    switching_costs: true      # lambda = 0.5 when true, 0 when false
    solver: "piqp"             # CasADi solver plugin: piqp (default, fastest exact) or ipopt
    seed: 0
    plan_timeout_s: 30.0       # lock-step wait for a plan before the fallback [s wall]
    solve_budget_s: 0.0        # a solve slower than this [s] is not applied (the fallback acts); 0 = no budget
    model_efficiency: 0.9110434  # one-way efficiency the FHC plans with (sqrt 0.83); 0 = from the community
    plant_iterations: 0        # plant-aware FHC: re-solves with the plan's power-dependent efficiency (0 = constant)
    bag_split_mb: 0            # start a new bag file past this size [MB]; 0 = one file
    replay_bag: ""             # forecast=replay: issue the forecasts recorded in this bag (ems replay sets it)
    adaptive_revision_kwh: 0.0 # adaptive commitment (v_o = 1): re-solve only when the forecast moved by more [kWh]; 0 = off
    adaptive_max_v: 12         # ... or when the committed plan is this many hours old
    model_path: ""             # trained forecaster; empty = the default under models/
    revision_blend: 0.0        # stability-aware revision: weight of the previous issue at the last lead (0 = off)
