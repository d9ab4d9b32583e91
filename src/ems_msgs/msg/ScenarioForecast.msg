# The forecaster, every v_F hours.
builtin_interfaces/Time stamp
uint32 origin_step                   # first target hour k
uint32 horizon                       # H_F = H + v_F - 1 targets: hours k .. k+H_F-1
uint32 next_origin_step              # k + v_F: when the next revision will come
uint32 n_scenarios                   # N; 1 for a point forecast
string[] building_ids                # B
float64[] point                      # B*H_F, [building][lead]: uncontrollable net load, kWh
float64[] scenarios                  # N*B*H_F, [scenario][building][lead]
float64[] weights                    # N, sums to 1
string method                        # e.g. "lgbm+linear/gaussian_proportional"
