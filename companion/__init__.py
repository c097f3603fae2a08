"""slope-lander companion: land a PX4 quadrotor on a slope with finite-horizon LQ tracking + a robust compensator."""

__version__ = "0.1.0"
