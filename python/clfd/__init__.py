"""clfd: viewpoint-invariant visual representations of robot tasks from multi-view demos.

The numeric core lives in the Rust extension ``clfd._native``; this package re-exports what
users need from it and adds the torch layer.
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _package_version

from clfd import _native
from clfd._native import PHASES, ClfdError, DataError, InvalidInputError

try:
    __version__ = _package_version("clfd")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = _native.__version__

if _native.__version__ != __version__:
    raise ImportError(
        f"clfd {__version__} found the native extension of version {_native.__version__}: "
        "rebuild it with `make build` (or `maturin develop --release`)"
    )

__all__ = ["PHASES", "ClfdError", "DataError", "InvalidInputError", "__version__"]
