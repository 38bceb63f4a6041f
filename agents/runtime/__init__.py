"""An agent as its own process (`rdv agent <name>`): the inbox that validates what the bus
hands over, the liveness view of the run's processes, the step gate that says when a step's
data are all here, the recorder, the publisher, and the daemon's loop over them. The sim and
the shaper daemons (sim/runtime/) share the inbox and the liveness watch."""
