"""The building gateway: a real site's community node (Modbus TCP devices, wall-clock time)."""
