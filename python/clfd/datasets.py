"""Deprecated: renamed :mod:`clfd.sampling` (#17), so that ``clfd.data`` (the demo store) and
this module no longer read alike. Importing it warns; it goes in the next release."""

import warnings

from clfd.sampling import *  # noqa: F403
from clfd.sampling import NORMALIZATIONS as NORMALIZATIONS
from clfd.sampling import __all__ as __all__

warnings.warn(
    "clfd.datasets is deprecated: it is clfd.sampling now", DeprecationWarning, stacklevel=2
)
