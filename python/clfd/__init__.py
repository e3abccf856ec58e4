"""clfd: viewpoint-invariant visual representations of robot tasks from multi-view demos.

The numeric core lives in the Rust extension ``clfd._native``; this package re-exports what
users need from it and adds the torch layer.
"""

import ctypes as _ctypes
import importlib.util as _importlib_util
import os as _os
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _package_version


def _load_tritons_llvm_first() -> None:
    """Loads triton's native library (if triton is installed) before our renderer can load
    Mesa's. llvmpipe links the system's libLLVM, whose C++ statics are GNU-unique symbols
    that bind process-wide whatever the dlopen flags; triton's library carries its own LLVM,
    and loaded second (``import torchvision`` or ``stable_baselines3`` after rendering) its
    static initialisers ran into libLLVM-15's option registry and crashed the process. In the
    other order both work, and rendered frames are bit-identical (checked). About 0.1 s."""
    spec = _importlib_util.find_spec("triton")
    if spec is None or spec.origin is None:
        return
    library = _os.path.join(_os.path.dirname(spec.origin), "_C", "libtriton.so")
    if _os.path.exists(library):
        try:
            _ctypes.CDLL(library, mode=_os.RTLD_LOCAL)
        except OSError:  # a broken triton install: torch will say so if it needs it
            pass


_load_tritons_llvm_first()

from clfd import _native  # noqa: E402
from clfd._native import PHASES, ClfdError, DataError, InvalidInputError  # noqa: E402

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
