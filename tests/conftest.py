"""Shared fixtures: a small data set generated once per test session by the real generator."""

from __future__ import annotations

import pytest
from clfd import data

TINY = {"demos": 3, "resolution": 32, "cameras": ["front", "wrist", "top"], "jobs": 2}


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("data") / "tiny"
    report = data.generate(out, splits=(1, 1, 1), progress=False, **TINY)
    assert report["written"] == TINY["demos"], report
    return str(out)


SMALL = {"demos": 6, "resolution": 48, "cameras": ["front", "top", "overhead"], "jobs": 2}


@pytest.fixture(scope="session")
def small_demos(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Enough demos (4 train, 1 val, 1 test) for training to show what it learns."""
    out = tmp_path_factory.mktemp("data") / "small"
    report = data.generate(out, splits=(4, 1, 1), robot_urdf=None, progress=False, **SMALL)
    assert report["written"] == SMALL["demos"], report
    return str(out)
