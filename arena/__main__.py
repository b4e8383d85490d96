"""``python -m arena``: the `arena` command line (how `arena up` starts its children)."""

import sys

from arena.cli import main

sys.exit(main())
