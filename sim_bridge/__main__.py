"""`python -m sim_bridge`: one vehicle in real time (see sim_bridge/process.py)."""

import sys

from sim_bridge.process import main

sys.exit(main())
