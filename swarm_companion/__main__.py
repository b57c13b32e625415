import sys

from swarm_companion.cli import main

sys.exit(main())
