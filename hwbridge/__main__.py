"""``python -m hwbridge`` is ``fcswarm hwbridge``."""

import sys

from fcswarm.cli import main

raise SystemExit(main(["hwbridge", *sys.argv[1:]]))
