# The planner host: forecaster and optimiser on wall-clock time, fed by the gateway's observations.
# Same keys as src/ems_bringup/config/params.yaml; installed as /etc/ems/planner_params.yaml.
/**:
  ros__parameters:
    use_sim_time: false        # the gateway publishes no /clock: wall-clock time
    site: "/etc/ems/site"      # the same site folder as the gateway's (step, calendar, history)
    phase: "3"                 # without a site: a CityLearn phase's data
    buildings: ""              # "" = every building of the site; else ids as in devices.yaml
    start_step: 0              # <= the first hour the gateway publishes (revisions count from here)
    v_f: 1                     # forecast revision period [steps]
    v_o: 1                     # re-optimisation period [steps]
    horizon: 24                # optimiser horizon H [steps, or e.g. "24h"]; <= the gateway's price horizon
    forecast: "point"          # point | scenarios (perfect needs the future: simulation only)
    generator: "residual_trajectories"
    n_scenarios: 75
    switching_costs: true
    solver: "piqp"
    seed: 0
    model_efficiency: 0.9110434
    model_path: "/var/lib/ems/models/site.model.zip"  # the site's model (ems train --site ... --model
                               # this file first); ems retrain swaps it, the forecaster reloads it
                               # "": the global model, $EMS_MODEL_DIR/forecaster_leads<H+v_f-1>_seed<seed>.model.zip
    revision_blend: 0.0
