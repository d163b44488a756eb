"""DAQ abstraction and its backends: sim, serial (TankDAQ-S), CAN (TankDAQ-C)."""
