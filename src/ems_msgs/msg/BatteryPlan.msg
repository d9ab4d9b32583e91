# The optimiser, every v_O hours.
builtin_interfaces/Time stamp
uint32 origin_step                   # first planned hour k
uint32 horizon                       # H
uint32 commit_steps                  # v_O: the community applies hours k .. k+v_O-1 of this plan
uint32 forecast_origin_step          # the forecast it used
string[] building_ids
float64[] energy_kwh                 # B*H, [building][hour], +charge / -discharge, building side
float64[] soc_kwh                    # B*H, planned SOC at the end of each hour
float64 objective
float64 solve_time_s
string solver
string status                        # "optimal", or why a fallback was used
