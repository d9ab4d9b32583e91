# The site: one entry per building, its meter and battery on Modbus TCP, and the battery's
# commissioning limits (the envelope uses the smaller of these and what the device reports).
# register_map paths are relative to this file.
buildings:
  - id: Building_11                 # the id the forecaster/optimiser and the site data know
    meter:
      host: 192.168.10.21
      port: 502
      unit_id: 1
      register_map: vendor_meter.yaml
    battery:
      host: 192.168.10.22
      port: 502
      unit_id: 1
      register_map: vendor_battery.yaml
      max_charge_kw: 5.0
      max_discharge_kw: 5.0
      efficiency: 0.9               # nominal round-trip efficiency, reported to the optimiser
