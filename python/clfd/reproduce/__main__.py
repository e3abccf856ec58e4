"""``python -m clfd.reproduce``: the same as ``clfd reproduce``."""

import sys

from clfd.reproduce.command import main

sys.exit(main())
