"""Vehicle links behind one interface: pymavlink (default) and MAVSDK backends."""

from __future__ import annotations

import os

# Message ids above 255 (camera tracking) exist only in MAVLink 2; pymavlink picks its wire protocol
# from this variable when mavutil is imported, so set it first and re-select the dialect if mavutil
# was imported before us.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect(mavutil.current_dialect)
