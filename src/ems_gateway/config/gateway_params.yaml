# The gateway node on a site (wall-clock time, one control period = one step of the site).
# The forecaster and optimiser on the planner host take the same phase/horizon/v_f/v_o keys from
# src/ems_bringup/config/params.yaml, with use_sim_time false.
/**:
  ros__parameters:
    site: "/etc/ems/site"       # the site folder (site.yaml: step, time zone, tariff, carbon, weather, devices)
    site_file: ""               # the device file (meters, batteries, register maps); "" = site.yaml's devices
    phase: "3"                  # without a site: a CityLearn 2022 phase's data
    horizon: 24                 # steps of tariff and carbon in each observation (>= the optimiser's H)
    period_s: 0.0               # one control period [s wall]; 0 = the site's step; 0.1-3 s in accelerated tests
    control_period_s: 1.0       # read the batteries, apply the envelope, write setpoints [s]
    epoch_s: 0.0                # wall time (unix s) at which step epoch_step starts; 0 = the site's first
                                # timestamp (without a site: the start of this UTC year)
    epoch_step: 0               # so that, by default, step = steps since the site's data begin
    run_hours: 0                # stop after this many hour boundaries; 0 = run until stopped
    soc_min_frac: 0.1           # SOC kept inside [soc_min_frac, soc_max_frac] x capacity (measured SOC)
    soc_max_frac: 0.9
    ramp_kw_per_s: 0.5          # setpoint ramp-rate limit [kW per s wall]
    watchdog_timeout_s: 900.0   # no valid plan covering now for this long -> safe setpoint [s wall]
    safe_setpoint_kw: 0.0       # the watchdog's setpoint (still inside the SOC and power limits)
    modbus_timeout_s: 0.5       # per request
    reconnect_min_s: 1.0        # reconnect backoff, doubling up to reconnect_max_s
    reconnect_max_s: 60.0
    bag_path: ""                # record to this new folder; or
    bag_dir: "/var/lib/ems/bags"  # a new folder gateway-<UTC time>-h<step> in here at start; both empty = no bag
    bag_split_hours: 24         # with bag_dir: a new bag whenever step % this == 0 (24: one bag per UTC day); 0 = one bag
