# A vendor's meter register map: the building's grid connection plus its PV production meter (an
# example of the YAML map format for devices that do not speak SunSpec; a SunSpec meter needs no
# map, its models are discovered: docs/gateway.md). Holding registers, 0-based wire addresses;
# 32-bit values high word first; value = raw * 10^SF in `units`. The gaps are read as separate
# requests (registers the gateway does not need).
model: meter
description: "vendor grid meter (totals) and PV meter"
registers:
  GridW:        {address: 40087, type: int32, scale: W_SF, units: W, role: power, min: -1000000, max: 1000000,
                 description: "total real power, + import (32-bit: large sites)"}
  W_SF:         {address: 40091, type: sunssf}
  WhExp:        {address: 40107, type: acc32, scale: Wh_SF, units: Wh, role: export_energy}
  WhImp:        {address: 40115, type: acc32, scale: Wh_SF, units: Wh, role: import_energy}
  Wh_SF:        {address: 40123, type: sunssf}
  PV_W:         {address: 40200, type: int16, scale: PV_W_SF, units: W, role: pv_power, min: 0, max: 1000000}
  PV_TotWh:     {address: 40201, type: acc32, scale: PV_Wh_SF, units: kWh, role: pv_energy}
  PV_W_SF:      {address: 40203, type: sunssf}
  PV_Wh_SF:     {address: 40204, type: sunssf}
