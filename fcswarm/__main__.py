"""``python -m fcswarm`` is the ``fcswarm`` command."""

from fcswarm.cli import main

raise SystemExit(main())
