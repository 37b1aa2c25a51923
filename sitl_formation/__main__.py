import sys

from sitl_formation.launch.cli import main

sys.exit(main())
