"""``python -m agent`` is ``fcswarm agent``."""

import sys

from fcswarm.cli import main

raise SystemExit(main(["agent", *sys.argv[1:]]))
