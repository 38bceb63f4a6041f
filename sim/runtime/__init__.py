"""How a run is run: in one process (runner.py), or as processes on loopback (launch.py starts
the sim daemon simd.py, the shaper daemon shaperd.py, every agent daemon and, under the
autopilot plant, the bridge), and the standalone emulated-autopilot daemon (autopilotd.py)."""
