# Published by the gateway on /ems/gateway/event: every safety intervention, device fault and plan
# rejection, with its reason, and once per hour and building a "status" report.
builtin_interfaces/Time stamp        # wall-clock time of the event
uint32 step                          # the hour k it belongs to
string building_id                   # "" for site-wide events
string kind                          # status | watchdog | invalid_request | power_limit | soc_max | soc_min | ramp
                                     # | plan_rejected | device_offline | device_timeout | device_recovered
                                     # | register_rejected | write_refused | stale_data | safe_shutdown
string reason                        # human-readable: names the register, limit or plan field
float64 requested_kw                 # the plan's power for now (NaN: no plan)
float64 setpoint_kw                  # the setpoint written (NaN: nothing written)
float64 soc_kwh                      # the measured SOC used (NaN: unknown)
bool stale                           # the building's data in the latest observation is held, not measured
string[] stale_fields                # which observation fields were held
