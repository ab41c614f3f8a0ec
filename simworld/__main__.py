"""``python -m simworld`` is ``fcswarm world``."""

import sys

from fcswarm.cli import main

raise SystemExit(main(["world", *sys.argv[1:]]))
