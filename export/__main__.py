"""``python -m export ...`` is ``edge export ...``."""

import sys

from edge.cli import main

raise SystemExit(main(["export", *sys.argv[1:]]))
