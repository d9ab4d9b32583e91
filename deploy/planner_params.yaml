# The planner host: forecaster and optimiser on wall-clock time, fed by the gateway's observations.
# Same keys as src/ems_bringup/config/params.yaml; installed as /etc/ems/planner_params.yaml.
/**:
  ros__parameters:
    use_sim_time: false        # the gateway publishes no /clock: wall-clock time
    phase: "3"                 # site data the gateway uses (only forecast=perfect reads it here)
    buildings: "11"            # the site's buildings, as in site.yaml
    start_step: 0              # <= the first hour the gateway publishes (revisions count from here)
    v_f: 1                     # forecast revision period [h]
    v_o: 1                     # re-optimisation period [h]
    horizon: 24                # optimiser horizon H [h]; <= the gateway's price horizon
    forecast: "point"          # point | scenarios (perfect needs the future: simulation only)
    generator: "residual_trajectories"
    n_scenarios: 75
    switching_costs: true
    solver: "piqp"
    seed: 0
    model_efficiency: 0.9110434
    model_path: ""             # "": $EMS_MODEL_DIR/forecaster_leads<H+v_f-1>_seed<seed>.model.zip, trained at first start if missing
    revision_blend: 0.0
