# A vendor's battery inverter register map (an example of the YAML map format for devices that do
# not speak SunSpec; a SunSpec device needs no map, its models are discovered: docs/gateway.md).
# Holding registers, 0-based wire addresses; 32-bit values high word first. Each value register
# names its scale-factor (sunssf) register: value = raw * 10^SF, in `units`. One scale factor
# per quantity, as a datasheet gives them. `sign: -1`: the device counts discharge as positive;
# the gateway uses +charge (building side).
model: battery
description: "vendor battery inverter: ratings, SOC, counters and a power setpoint"
registers:
  CapRtg:        {address: 40072, type: uint16, scale: Cap_SF, units: Wh, role: capacity, min: 0, max: 1000000,
                  description: "usable energy rating (nameplate)"}
  ChaRteMax:     {address: 40073, type: uint16, scale: Rte_SF, units: W, role: max_charge_power, min: 0, max: 100000}
  DisChaRteMax:  {address: 40074, type: uint16, scale: Rte_SF, units: W, role: max_discharge_power, min: 0, max: 100000}
  SoC:           {address: 40075, type: uint16, scale: SoC_SF, units: "%", role: soc, min: 0, max: 100}
  SoH:           {address: 40076, type: uint16, scale: SoH_SF, units: "%", role: state_of_health, min: 0, max: 100}
  P:             {address: 40077, type: int16, scale: W_SF, units: W, role: power, sign: -1,
                  description: "AC power, + discharge"}
  WhCha:         {address: 40078, type: acc32, scale: Wh_SF, units: Wh, role: charge_energy,
                  description: "lifetime AC energy charged"}
  WhDisCha:      {address: 40080, type: acc32, scale: Wh_SF, units: Wh, role: discharge_energy}
  PSet:          {address: 40082, type: int16, scale: W_SF, units: W, role: setpoint, sign: -1, access: rw,
                  min: -100000, max: 100000, description: "AC power setpoint, + discharge"}
  Cap_SF:        {address: 40083, type: sunssf}
  W_SF:          {address: 40084, type: sunssf}
  SoC_SF:        {address: 40085, type: sunssf}
  Wh_SF:         {address: 40086, type: sunssf}
  SoH_SF:        {address: 40087, type: sunssf}
  Rte_SF:        {address: 40088, type: sunssf}
