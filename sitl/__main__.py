import sys

from swarmctl_sitl.cli import main

sys.exit(main())
