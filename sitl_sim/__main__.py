"""``python -m sitl_sim --drones N --speedup K ...``: the simulator as its own process.

Prints one line per drone, then ``ready: ...`` once every endpoint is bound (``--json``: one
``{"ready": ...}`` object), then status lines; SIGINT/SIGTERM stop it cleanly.
"""

import sys

from .cli import main

sys.exit(main())
