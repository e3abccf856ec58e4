"""``python -m clfd.reproduce``: the same as ``clfd reproduce``."""

import sys

from clfd import cli

sys.exit(cli.main(["reproduce", *sys.argv[1:]]))
