"""The benchmarks (`rdv bench <what>`): solve times against ipopt (solve.py), per fleet size
(scale.py, and the suite), agent start-up (startup.py), the runtime (runtime.py) and the
MAVLink path (autopilot.py)."""
