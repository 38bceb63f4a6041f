"""The MAVLink edge: every protocol detail that both ends of a bridge-autopilot link need,
written once and imported by the bridge (bridge/) and by the emulated autopilots
(sim/world/autopilot.py): the ENU <-> NED frames (:mod:`.frames`), the position target's
frames, type-mask bits and fields (:mod:`.targets`), the flight-mode tables (:mod:`.modes`),
MAVLink 2 signing and its key files (:mod:`.signing`) and a connection bound to MAVLink 2
(:mod:`.connection`). Nothing here knows the bridge's or the emulator's own policy.
"""
