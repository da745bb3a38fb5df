"""Mission service: plan low over terrain, track with MPC, fly over MAVLink, replan on threats."""

import logging

__all__ = ["__version__"]
__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
