"""Alignment error, nearest neighbours, retrieval neighbours, Kendall's tau and cosine
similarity on numpy arrays.

Thin wrappers over the Rust kernels in ``clfd._native``. Inputs are ``L x D`` arrays of
embeddings (one row per frame). C-contiguous float32 arrays are passed through without a copy;
anything else array-like (float64, a non-contiguous view, a torch tensor on the CPU, a list)
is first converted with ``np.ascontiguousarray(x, dtype=np.float32)``, which copies.

Alignment error is the TCN definition (see DESIGN.md): for synchronized views ``a`` and ``b``
of ``L`` frames, ``AE(a, b) = mean_i |i - j*(i)| / L`` with ``j*(i)`` the nearest frame of ``b``
to frame ``i`` of ``a``; reported in percent. Nearest-neighbour ties go to the lower index.

The kernels run with the best instruction set the CPU has (``instruction_set()``); the
environment variable ``CLFD_ISA=avx512|avx2|baseline`` forces one for the whole process, and
``nearest_neighbours`` / ``cosine_similarity`` take ``isa=`` for one call. A path the CPU lacks
is refused with ``InvalidInputError``, never silently replaced.

Kendall's tau is Temporal Cycle-Consistency's (Dwibedi et al. 2019): match every frame of
``u`` to its nearest frame of ``v``, then Kendall's tau-b of the frame order against the matched
order (``scipy.stats.kendalltau(arange(n), matches)``, which TCC's evaluation calls): 1 when the
matches keep the order, -1 when they reverse it, NaN when every frame matches one frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from clfd import _native
from clfd._native import InvalidInputError

__all__ = [
    "alignment_error",
    "alignment_error_set",
    "cosine_similarity",
    "instruction_set",
    "instruction_sets",
    "k_nearest_neighbours",
    "kendall_tau",
    "kendall_tau_pairs",
    "nearest_neighbours",
]


def _as_f32_matrix(x: npt.ArrayLike, name: str) -> npt.NDArray[np.float32]:
    if isinstance(x, np.ndarray) and x.dtype == np.float32 and x.flags.c_contiguous:
        return x
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if np.iscomplexobj(x):  # the cast would drop the imaginary part with only a warning
        raise InvalidInputError(f"{name}: complex values ({x.dtype}); embeddings are real")
    if x.dtype.kind == "f" and x.dtype.itemsize > 4 and x.size:
        biggest = float(np.nanmax(np.abs(x), initial=0.0))
        if np.isfinite(biggest) and biggest > float(np.finfo(np.float32).max):
            raise InvalidInputError(
                f"{name}: values up to {biggest:.3g} do not fit float32 (max 3.4e38)"
            )  # was reported as "NaN or inf" after the cast
    try:
        return np.ascontiguousarray(x, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise InvalidInputError(f"{name}: cannot be read as a float32 array ({e})") from None


def nearest_neighbours(
    query: npt.ArrayLike, reference: npt.ArrayLike, *, isa: str | None = None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """For each row of ``query`` the index of, and distance to, its nearest row of ``reference``.

    ``isa`` forces a kernel path for this call (one of ``instruction_sets()``).

    Raises:
        InvalidInputError: wrong rank, empty, NaN/inf, mismatched embedding dimension, or a
            kernel path this CPU lacks.
    """
    return _native.nearest_neighbours(
        _as_f32_matrix(query, "query"), _as_f32_matrix(reference, "reference"), isa=isa
    )


def k_nearest_neighbours(
    query: npt.ArrayLike, reference: npt.ArrayLike, k: int, *, isa: str | None = None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """For each row of ``query`` its ``k`` nearest rows of ``reference``, nearest first:
    ``(index, distance)``, both ``len(query) x min(k, len(reference))``. Ranked as
    :func:`nearest_neighbours` ranks (``k=1`` gives its answer); ties go to the lower index.

    Raises:
        InvalidInputError: ``k < 1``, or as ``nearest_neighbours``.
    """
    return _native.k_nearest_neighbours(
        _as_f32_matrix(query, "query"), _as_f32_matrix(reference, "reference"), int(k), isa=isa
    )


def kendall_tau(query: npt.ArrayLike, reference: npt.ArrayLike) -> float:
    """Kendall's tau of the nearest-neighbour alignment of ``query`` to ``reference`` (TCC's
    definition, see the module); the two may differ in length. NaN where undefined.

    Raises:
        InvalidInputError: as ``nearest_neighbours``.
    """
    return _native.kendall_tau(
        _as_f32_matrix(query, "query"), _as_f32_matrix(reference, "reference")
    )


def kendall_tau_pairs(
    sequences: Sequence[npt.ArrayLike], pairs: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """:func:`kendall_tau` of every ``(query, reference)`` row of ``pairs`` (``P x 2``
    indices into ``sequences``), in parallel, each reference packed once; NaN where undefined.

    Raises:
        InvalidInputError: ``pairs`` not ``P x 2`` integers or out of range, or any array as
            in ``nearest_neighbours``.
    """
    table = np.asarray(pairs)
    if table.size == 0:
        return np.zeros(0)
    if table.ndim != 2 or table.shape[1] != 2 or table.dtype.kind not in "iu":
        raise InvalidInputError(
            f"pairs: expected a P x 2 array of integer indices, got shape {table.shape} of "
            f"{table.dtype}"
        )
    converted = [_as_f32_matrix(s, f"sequences[{i}]") for i, s in enumerate(sequences)]
    return _native.kendall_tau_pairs(converted, [(int(q), int(r)) for q, r in table])


def alignment_error(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Alignment error AE(a, b) in percent; not symmetric (frames of ``a`` are matched in ``b``).

    Raises:
        InvalidInputError: as ``nearest_neighbours``, or ``a`` and ``b`` differ in length.
    """
    return _native.alignment_error(_as_f32_matrix(a, "a"), _as_f32_matrix(b, "b"))


def alignment_error_set(
    demos: Sequence[Sequence[npt.ArrayLike]], *, return_pairs: bool = False
) -> float | tuple[float, npt.NDArray[np.float64]]:
    """Alignment error in percent of a whole evaluation set, ``demos[d][v]`` an ``L_d x D`` array.

    The mean is over every ordered pair of distinct views of every demo (the TCN paper's and
    CLfD's Table 1 figure). With ``return_pairs`` also returns the ``P x 4`` array of
    ``(demo, query view, reference view, percent)`` rows.

    Raises:
        InvalidInputError: no demos, a demo with under 2 views, unsynchronized views, or any
            array as in ``nearest_neighbours``.
    """
    converted = [
        [_as_f32_matrix(view, f"demos[{d}][{v}]") for v, view in enumerate(views)]
        for d, views in enumerate(demos)
    ]
    mean, pairs = _native.alignment_error_set(converted)
    return (mean, pairs) if return_pairs else mean


def cosine_similarity(
    a: npt.ArrayLike, b: npt.ArrayLike, *, isa: str | None = None
) -> npt.NDArray[np.float32]:
    """The ``len(a) x len(b)`` cosine-similarity matrix; all-zero rows give 0.

    ``isa`` as in ``nearest_neighbours``.

    Raises:
        InvalidInputError: as ``nearest_neighbours``, or a result larger than the memory this
            machine has available (200k x 200k was a 160 GB allocation that aborted).
    """
    return _native.cosine_similarity(_as_f32_matrix(a, "a"), _as_f32_matrix(b, "b"), isa=isa)


def instruction_set() -> str:
    """The kernel path in use: ``CLFD_ISA`` if set, else the best this CPU has.

    Raises:
        InvalidInputError: ``CLFD_ISA`` names an unknown path or one this CPU lacks.
    """
    return _native.metrics_instruction_set()


def instruction_sets() -> list[str]:
    """Every kernel path this CPU can run, best first: ``avx512``, ``avx2``, ``baseline``."""
    return _native.metrics_instruction_sets()
