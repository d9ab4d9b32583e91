# Published by the community (simulator or gateway) at the start of hour k.
builtin_interfaces/Time stamp        # start of hour k (sim time in simulation)
uint32 step                          # k, hour index from the start of the data
string[] building_ids
float64[] non_shiftable_load_kwh     # hour k-1, per building
float64[] solar_generation_kwh       # hour k-1, per building
float64[] battery_energy_kwh         # energy actually applied in hour k-1, +charge (building side)
string plan_status                   # how hour k-1's energy was chosen: "plan", or the fallback and why
float64[] net_consumption_kwh        # hour k-1: load - solar + battery
float64[] soc_kwh                    # state of charge at the start of hour k
float64[] capacity_kwh               # current (degraded) capacity
float64[] nominal_power_kw           # battery power rating
float64[] efficiency                 # nominal round-trip efficiency of the schema
uint32 price_horizon                 # Hp
float64[] price_per_kwh              # hours k .. k+Hp-1 (known tariff)
float64[] carbon_kg_per_kwh          # hours k .. k+Hp-1 (treated as known)
float64 previous_price_per_kwh       # hour k-1's tariff and carbon intensity (for the KPIs)
float64 previous_carbon_kg_per_kwh
string[] exogenous_names             # weather now and its 6/12/24 h predictions, calendar
float64[] exogenous_values           # hour k-1 (the last published row)
bool done                            # true on the last observation of the run
