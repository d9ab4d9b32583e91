# The metrics node, every step.
builtin_interfaces/Time stamp
uint32 step
string[] names                       # cost, carbon, ramping, one_minus_load_factor, grid, score,
float64[] values                     # score_no_switching, mae, mac_v, mac_h, ...
