"""`python -m teleop ...`: the same as the `teleop` command (teleop.cli.main)."""

import sys

from teleop.cli import main

sys.exit(main())
