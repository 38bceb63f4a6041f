"""``python -m sim.cli ...``: the same as ``rdv ...`` (how the launcher starts the processes)."""

import sys

from sim.cli.main import main

sys.exit(main())
