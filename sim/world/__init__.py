"""The world of a run: the plants (the direct plant of the paper, the autopilot plant of
emulated ArduCopter-like autopilots flying JSBSim quadrotors), the disturbances and the
sensors. Pure simulation: the daemons that serve it are in sim/runtime/."""
