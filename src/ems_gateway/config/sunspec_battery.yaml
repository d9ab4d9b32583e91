# Battery inverter register map, in the style of SunSpec model 802 (battery) with a model-124-like
# power setpoint. Holding registers, 0-based wire addresses; 32-bit values high word first.
# Each value register names its scale-factor (sunssf) register: value = raw * 10^SF, in `units`.
# `sign: -1`: the device counts discharge as positive; the gateway uses +charge (building side).
model: battery
description: "SunSpec-style battery inverter (802 subset + setpoint)"
registers:
  WHRtg:         {address: 40072, type: uint16, scale: WHRtg_SF, units: Wh, role: capacity, min: 0, max: 1000000,
                  description: "usable energy rating (nameplate)"}
  WChaRteMax:    {address: 40073, type: uint16, scale: W_SF, units: W, role: max_charge_power, min: 0, max: 100000}
  WDisChaRteMax: {address: 40074, type: uint16, scale: W_SF, units: W, role: max_discharge_power, min: 0, max: 100000}
  SoC:           {address: 40075, type: uint16, scale: SoC_SF, units: "%", role: soc, min: 0, max: 100}
  SoH:           {address: 40076, type: uint16, scale: SoC_SF, units: "%", role: state_of_health, min: 0, max: 100}
  W:             {address: 40077, type: int16, scale: W_SF, units: W, role: power, sign: -1,
                  description: "AC power, + discharge"}
  WhCha:         {address: 40078, type: acc32, scale: Wh_SF, units: Wh, role: charge_energy,
                  description: "lifetime AC energy charged"}
  WhDisCha:      {address: 40080, type: acc32, scale: Wh_SF, units: Wh, role: discharge_energy}
  WSet:          {address: 40082, type: int16, scale: W_SF, units: W, role: setpoint, sign: -1, access: rw,
                  min: -100000, max: 100000, description: "AC power setpoint, + discharge"}
  WHRtg_SF:      {address: 40083, type: sunssf}
  W_SF:          {address: 40084, type: sunssf}
  SoC_SF:        {address: 40085, type: sunssf}
  Wh_SF:         {address: 40086, type: sunssf}
