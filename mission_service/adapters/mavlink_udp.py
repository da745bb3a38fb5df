"""The former name of the MAVLink endpoint, kept while ``service.py`` imports it from here:
the endpoint now takes every transport (:mod:`mission_service.adapters.mavlink_link`)."""

from __future__ import annotations

from mission_service.adapters.mavlink_link import MavlinkEndpoint as UdpMavlink

__all__ = ["UdpMavlink"]
