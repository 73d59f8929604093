"""``python -m pset4 ...`` is the ``pset4`` command."""

import sys

from pset4.cli import main

sys.exit(main())
