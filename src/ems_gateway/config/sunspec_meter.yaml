# Building meter at the grid connection plus the PV production meter, in the style of SunSpec
# model 203 (three-phase wye meter; only the totals the gateway reads). Holding registers, 0-based
# wire addresses; 32-bit values high word first; value = raw * 10^SF in `units`. The gaps are
# read as separate requests (per-phase registers the gateway does not need).
model: meter
description: "SunSpec-style grid meter (203 subset) and PV meter"
registers:
  W:            {address: 40087, type: int32, scale: W_SF, units: W, role: power, min: -1000000, max: 1000000,
                 description: "total real power, + import (32-bit: large sites)"}
  W_SF:         {address: 40091, type: sunssf}
  TotWhExp:     {address: 40107, type: acc32, scale: TotWh_SF, units: Wh, role: export_energy}
  TotWhImp:     {address: 40115, type: acc32, scale: TotWh_SF, units: Wh, role: import_energy}
  TotWh_SF:     {address: 40123, type: sunssf}
  PV_W:         {address: 40200, type: int16, scale: PV_W_SF, units: W, role: pv_power, min: 0, max: 1000000}
  PV_TotWh:     {address: 40201, type: acc32, scale: PV_Wh_SF, units: kWh, role: pv_energy}
  PV_W_SF:      {address: 40203, type: sunssf}
  PV_Wh_SF:     {address: 40204, type: sunssf}
