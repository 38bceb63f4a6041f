"""``python -m bridge ...``: the same as ``rdv bridge ...``."""

import sys

from bridge.daemon import main

sys.exit(main())
