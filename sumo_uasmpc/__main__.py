"""``python -m sumo_uasmpc`` is the ``sumo-uasmpc`` command."""

import sys

from sumo_uasmpc.cli import main

sys.exit(main())
