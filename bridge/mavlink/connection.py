"""A pymavlink connection bound to MAVLink 2 on its own, as both ends open theirs.

pymavlink switches dialects process-wide (the ``MAVLINK20`` environment variable); binding the
v20 dialect per connection leaves that switch untouched for other code in the process.
"""

from __future__ import annotations

from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as _ardupilotmega_v20

__all__ = ["mavlink2", "open_mavlink2"]

#: the dialect both ends speak (MAVLink 2, ArduPilot's message set): its constants and MAVError
mavlink2 = _ardupilotmega_v20


def open_mavlink2(url: str, system: int, component: int, *, robust: bool = False,
                  **kwargs: Any) -> Any:
    """A pymavlink connection to ``url`` speaking MAVLink 2 as (``system``, ``component``);
    ``robust``: skip bad bytes instead of stopping at them (a GCS reading a noisy link)."""
    conn = mavutil.mavlink_connection(url, source_system=system, source_component=component,
                                      **kwargs)
    mav = mavlink2.MAVLink(conn, srcSystem=system, srcComponent=component)
    if robust:
        mav.robust_parsing = True
    conn.mav = mav
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False  # no auto-switch (it would set MAVLINK20 process-wide)
    return conn
