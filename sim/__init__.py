"""Plant models and simulated TankDAQ devices."""
