"""The building gateway: the community node of a real site (Modbus TCP devices, wall-clock time)."""
