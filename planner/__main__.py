"""``python -m planner`` is ``fcswarm planner``."""

import sys

from fcswarm.cli import main

raise SystemExit(main(["planner", *sys.argv[1:]]))
