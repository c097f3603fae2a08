"""A Python stand-in for PX4 + a quadrotor: 6-DOF plant, slope contact, PX4-like autopilot, MAVLink endpoint."""
