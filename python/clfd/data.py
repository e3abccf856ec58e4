"""The demo store from Python: generate a data set, open it, read frames and states.

    >>> from clfd import data
    >>> data.generate("data/demos", demos=6, resolution=64)      # or `clfd gen-demos ...`
    >>> store = data.DemoStore("data/demos")
    >>> store.read_batch([0, 1], [5, 9], ["front", "wrist"]).shape
    (2, 64, 64, 3)

A store pickles as its path, so it can be handed to torch ``DataLoader`` workers.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
from collections.abc import Sequence
from typing import Any

from clfd._native import (
    GENERATOR_VERSION,
    DataError,
    DemoStore,
    InvalidInputError,
    generate_defaults,
    generate_demos,
    resolve_robot_urdf,
    verify_demos,
)

__all__ = [
    "DemoStore",
    "check_generator",
    "generate",
    "generate_defaults",
    "fixed_cameras",
    "manifest",
    "panda_urdf",
    "random_cameras",
    "resolve_robot",
    "verify",
]


def resolve_robot(
    robot_urdf: str | os.PathLike[str] | None = "auto",
    config: str | os.PathLike[str] | None = None,
) -> str | None:
    """The robot URDF to make a data set with, resolved as ``clfd-gen-demos`` resolves it.

    ``robot_urdf`` is ``"auto"`` (the default), ``None`` or ``"bundled"`` (the low-poly Panda
    bundled in the Rust crate), or a URDF path. ``"auto"`` takes, in order: the ``[robot]
    urdf`` of ``config``, ``CLFD_PANDA_URDF``, the real Panda of the installed PyPI package
    ``example-robot-data`` (STL collision meshes, DAE visuals), else the bundled Panda.
    Returns the path, or ``None`` for the bundled Panda.
    """
    requested = "bundled" if robot_urdf is None else os.fspath(robot_urdf)
    found = resolve_robot_urdf(
        requested,
        config=os.fspath(config) if config else None,
        search=[p for p in sys.path if p and pathlib.Path(p).is_dir()],
    )
    return os.fspath(found) if found is not None else None


def panda_urdf() -> str | None:
    """The Panda the simulator loads by default from Python: :func:`resolve_robot` of
    ``"auto"`` without a config (``None``: the bundled low-poly Panda)."""
    return resolve_robot("auto")


def generate(
    out: str | os.PathLike[str],
    *,
    demos: int | None = None,
    resolution: int | None = None,
    cameras: Sequence[str] | None = None,
    seed: int | None = None,
    jobs: int | None = None,
    shard: tuple[int, int] | None = None,
    png: bool | None = None,
    splits: tuple[int, int, int] | None = None,
    config: str | os.PathLike[str] | None = None,
    robot_urdf: str | os.PathLike[str] | None = "auto",
    progress: bool | None = None,
    random_cameras: int | None = None,
) -> dict[str, Any]:
    """Generates (or resumes) a data set of scripted demos; see ``clfd-gen-demos --help``.

    An option left ``None`` takes the simulator's default (:func:`generate_defaults`: 150
    demos at 128 px from seed 0, one job per core, all cameras, raw RGB, splits 100/25/25,
    a progress bar). ``jobs=0`` is also one job per core.

    The robot is :func:`resolve_robot` of ``robot_urdf`` and ``config`` (``"auto"``: the
    config's, ``CLFD_PANDA_URDF``, the real Panda when example-robot-data is installed, else
    the bundled low-poly Panda; ``None``: the bundled one; a path: any Panda-like URDF) and
    is recorded in the manifest (name, path, SHA-256) with the scene config.

    ``random_cameras``: K cameras named ``random0`` ... ``random{K-1}`` after the scene's,
    each at a viewpoint drawn per demo from the config's ``[random_cameras]`` distribution
    (docs/data.md), over the config's count; ``cameras=None`` records them with the rest.

    Returns the run's report: written, skipped (already there), failed_seeds, given_up,
    frames, seconds.

    Raises:
        InvalidInputError: an unknown camera, a bad resolution or shard.
        DataError: the output exists with other settings, or a file cannot be written.
    """
    for name, value, least in (("demos", demos, 1), ("resolution", resolution, 1),
                               ("seed", seed, 0), ("jobs", jobs, 0),
                               ("random_cameras", random_cameras, 0)):  # fmt: skip
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, int) or value < least
        ):
            raise InvalidInputError(f"{name} must be an integer >= {least}, got {value!r}")
    if shard is not None and (len(shard) != 2 or not 0 <= shard[0] < shard[1]):
        raise InvalidInputError(f"shard must be (i, n) with 0 <= i < n, got {shard!r}")
    if splits is not None and (len(splits) != 3 or min(splits) < 0 or sum(splits) == 0):
        raise InvalidInputError(
            f"splits must be 3 non-negative train/val/test proportions, got {splits!r}"
        )
    if cameras is not None and len(set(cameras)) != len(cameras):
        raise InvalidInputError(f"cameras are listed twice: {list(cameras)}")
    return generate_demos(
        os.fspath(out),
        demos=demos,
        resolution=resolution,
        cameras=list(cameras) if cameras else None,
        seed=seed,
        jobs=jobs,
        shard=shard,
        png=png,
        splits=splits,
        config=os.fspath(config) if config else None,
        robot_urdf=resolve_robot(robot_urdf, config) or "bundled",
        progress=progress,
        random_cameras=random_cameras,
    )


def manifest(store: DemoStore) -> dict[str, Any]:
    """The data set's manifest (cameras, resolution, splits, format version, ...)."""
    return json.loads(store.manifest_json())


def random_cameras(store: DemoStore) -> list[str]:
    """The data set's random cameras (``random0`` ...: drawn per demo, see
    ``generate(random_cameras=K)``), in the store's order."""
    return [c for c in store.cameras if c.startswith("random")]


def fixed_cameras(store: DemoStore) -> list[str]:
    """The data set's cameras that stand where the scene config puts them (all but the
    random ones), in the store's order: what evaluation measures on."""
    return [c for c in store.cameras if not c.startswith("random")]


ALLOW_STALE_DATA = "CLFD_ALLOW_STALE_DATA"
"""Set to 1 to train, evaluate or run the env on a data set made by an older generator."""


def check_generator(store: DemoStore) -> None:
    """Refuses a simulated data set made by another revision of demo generation than this
    build's (:data:`clfd._native.GENERATOR_VERSION`, recorded in the manifest as
    ``generator_version``; 0 before it was recorded): those made before the goal-pad fix (#27)
    show the pad at one place in every demo, not where the box is put down. Imported video and
    LeRobot data sets are not simulated and pass. ``CLFD_ALLOW_STALE_DATA=1`` overrides, for
    someone reproducing an old figure.

    Raises:
        DataError: one line saying why and how to regenerate.
    """
    recorded = manifest(store)
    if recorded.get("source") != "clfd-sim" or os.environ.get(ALLOW_STALE_DATA) == "1":
        return
    version = recorded.get("generator_version", 0)
    if version == GENERATOR_VERSION:
        return
    if version < GENERATOR_VERSION:
        why = (
            "its images show the goal pad at the first demo's goal in every demo (#27)"
            if version == 0
            else "its demos differ from what this build generates"
        )
        hint = (
            f"regenerate it: clfd gen-demos --out NEW_DIR --demos {recorded['demos']} "
            f"--res {recorded['width']}"
        )
    else:
        why = "this build is older than the one that made it"
        hint = "upgrade clfd"
    raise DataError(
        f"{store.path}: made by demo generator version {version}, this build's is "
        f"{GENERATOR_VERSION}: {why}; {hint} (or set {ALLOW_STALE_DATA}=1 to use it anyway)"
    )


def verify(path: str | os.PathLike[str]) -> list[tuple[str, str]]:
    """Every problem found in the data set at ``path`` as ``(file, problem)``; empty if sound."""
    return [(os.fspath(p), problem) for p, problem in verify_demos(os.fspath(path))]
