"""``python -m calibrate`` runs the CLI."""

import sys

from calibrate.cli import main

sys.exit(main())
