"""PyBullet multi-quadcopter simulator with a PX4-style MAVLink autopilot per drone."""
