"""``python -m flo``: the ``flo`` command."""

import sys

from flo.cli import main

sys.exit(main())
