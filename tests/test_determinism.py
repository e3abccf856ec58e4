"""Regression test for #31: the same seed gives the same demo on every CPU.

The recorded states (not images: rendering may differ by a rounding between adapters) of a
few seeds, hashed, for each robot. A CPU or build that simulates differently fails here,
rather than making data sets whose stored states the environment's place resets, which
replay them, later refuse. Hashes made on an AMD EPYC (Zen 3, AVX2 + FMA, glibc 2.36's libm);
reproduced on a Zen 4 (AVX-512).
"""

from __future__ import annotations

import hashlib

import clfd
import numpy as np
import pytest
from clfd import data

KEYS = ("joint_positions", "joint_velocities", "finger_positions", "tcp_position",
        "box_position", "box_rotation", "goal_position", "action", "stage", "phase")  # fmt: skip

RECORDED = {
    "bundled": {0: (197, "f8811903c8307fa3"), 1: (174, "bd2498d303dc03c0"),
                2: (173, "2aa925c2c49cbbbb")},
    "panda": {0: (197, "f33d63a8b96104ab"), 1: (174, "999b541aea4b9d1e"),
              2: (173, "518d6726c354e85a")},
}  # fmt: skip


def states_digest(states: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in KEYS:
        h.update(np.ascontiguousarray(states[key]).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("robot", sorted(RECORDED))
def test_scripted_demos_are_bit_identical_to_the_recorded_ones(robot):
    urdf = None if robot == "bundled" else data.resolve_robot("auto")
    if robot == "panda" and urdf is None:
        pytest.skip("example-robot-data is not installed")
    sim = clfd._native.Sim(robot_urdf=urdf)
    for seed, (steps, digest) in RECORDED[robot].items():
        demo = sim.scripted_demo(seed)
        got = (demo["steps"], states_digest(demo["states"]))
        assert got == (steps, digest), (
            f"{robot}, seed {seed}: {got} instead of {(steps, digest)}: this CPU or build "
            "simulates the Panda differently from the one that recorded the hashes, so data "
            "sets made here and there differ (place resets replay stored states and would "
            "refuse the other's); see docs/data.md, *Determinism across CPUs*"
        )


def test_generation_records_the_states_the_scripted_demo_gives(tmp_path):
    out = tmp_path / "demos"
    data.generate(out, demos=1, resolution=8, cameras=["front"], splits=(1, 0, 0),
                  robot_urdf=None, progress=False)  # fmt: skip
    store = data.DemoStore(str(out))
    steps, digest = RECORDED["bundled"][0]
    assert store.demos()[0]["steps"] == steps
    assert states_digest(store.states(0)) == digest
