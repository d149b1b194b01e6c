import sys

from swarm_sitl.cli import main

sys.exit(main())
