"""``python -m sitl_formation``: the ``sitl-formation`` command (:mod:`sitl_formation.launch.cli`). It imports that and nothing else."""

import sys

from sitl_formation.launch.cli import main

sys.exit(main())
