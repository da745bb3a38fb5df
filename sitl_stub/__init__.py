"""A quadrotor simulator behind a PX4-like autopilot that speaks MAVLink 2."""

__all__ = ["__version__"]
__version__ = "0.1.0"
