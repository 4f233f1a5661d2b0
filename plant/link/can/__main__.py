"""``python -m plant.link.can --write-dbc plant/link/plant.dbc`` (or ``--check-dbc PATH``)."""

import sys

from plant.link.can.cli import main

sys.exit(main())
