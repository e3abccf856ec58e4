"""What the cameras show, read from pixels (regression tests for #27).

For three releases every demo and every env episode drew the goal pad at the first scene's
goal while the box was put down elsewhere, and no test looked. Here the goal's and the box's
recorded positions, projected through the recorded camera calibration (what Foxglove does
with ``/tf`` and ``foxglove.CameraCalibration``), must land on green and red pixels.
"""

from __future__ import annotations

import json
import pathlib

import clfd
import numpy as np
import pytest
from clfd import data
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

SEEDS = 20
RES = 64
CAMERAS = ["wrist", "front", "top", "overhead", "right"]
PAD_HALF, BOX_HALF, PAD_TOP = 0.06, 0.025, 0.004  # the default scene's goal and cube


def _rotation(q: list[float]) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def project(
    point: np.ndarray, translation: list[float], rotation: list[float], k: list[float], side: int
) -> tuple[int, int] | None:
    """(column, row) of a world point in a ``side`` x ``side`` image of a camera with that
    optical frame and intrinsics, or None outside the image or behind the camera."""
    p = _rotation(rotation).T @ (np.asarray(point, float) - np.asarray(translation, float))
    if p[2] <= 0:
        return None
    u, v, _ = np.array(k, float).reshape(3, 3) @ (p / p[2])
    col, row = round(u), round(v)
    return (col, row) if 0 <= col < side and 0 <= row < side else None


def is_red(px: np.ndarray) -> bool:
    r, g, b = (int(c) for c in px)
    return r > 60 and r > 2 * g and r > 2 * b


def is_green(px: np.ndarray) -> bool:
    r, g, b = (int(c) for c in px)
    return g > 50 and 2 * g > 3 * r and 2 * g > 3 * b


def is_robot(px: np.ndarray) -> bool:
    """The robot is grey and black: a pixel of it in front of the pad or the box hides them,
    where table (brown) or sky (blue) there means they were drawn somewhere else."""
    return int(px.max()) - int(px.min()) <= 15


def pad_points(goal: np.ndarray) -> list[np.ndarray]:
    """The pad's centre and four points inset from its corners by a box width: wherever on
    the pad the box rests, some of them are bare pad."""
    inset = PAD_HALF - BOX_HALF
    return [np.array([goal[0], goal[1], PAD_TOP])] + [
        np.array([goal[0] + sx * inset, goal[1] + sy * inset, PAD_TOP])
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]


def check_image(
    image: np.ndarray,
    calibration: dict[str, list[float]],
    box: np.ndarray,
    goal: np.ndarray,
    label: str,
) -> tuple[int, int]:
    """Asserts that where the pad and the box project, the image shows them in their colour
    or the robot in front of them, never the table or the sky; returns (objects in view, of
    them unoccluded)."""
    frame = (calibration["translation"], calibration["rotation"], calibration["K"], len(image))
    pad = [w for w in (project(p, *frame) for p in pad_points(goal)) if w is not None]
    in_view = visible = 0
    if pad:
        in_view += 1
        colours = [image[row, col] for col, row in pad]
        if any(is_green(c) for c in colours):
            visible += 1
        else:
            assert all(is_robot(c) or is_red(c) for c in colours), (
                f"{label}: the goal pad's points {pad} show {[c.tolist() for c in colours]}: "
                "no green, and not hidden by the robot or the box"
            )
    at = project(box, *frame)
    if at is not None:
        in_view += 1
        colour = image[at[1], at[0]]
        if is_red(colour):
            visible += 1
        else:
            assert is_robot(colour), (
                f"{label}: the box centre {at} is {colour.tolist()}: not red, and not hidden "
                "by the robot"
            )
    return in_view, visible


def assert_mostly_visible(counts: list[tuple[int, int]], label: str) -> None:
    """Most objects in view were unoccluded, so the colour checks checked something."""
    in_view, visible = (sum(c) for c in zip(*counts, strict=True))
    assert visible > 0 and 4 * visible >= 3 * in_view, (
        f"{label}: only {visible} of {in_view} objects in view were unoccluded"
    )


@pytest.fixture(scope="module")
def twenty_demos(tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("pictures") / "demos"
    report = data.generate(
        out, demos=SEEDS, resolution=RES, cameras=CAMERAS, seed=100, jobs=2,
        splits=(1, 0, 0), robot_urdf=None, progress=False,
    )  # fmt: skip
    assert report["written"] == SEEDS, report
    return str(out)


def _recorded_calibrations(
    path: pathlib.Path, steps: set[int], cameras: list[str] = CAMERAS
) -> dict[int, dict]:
    """{step: {camera: calibration}} from a demo file's /tf and camera calibrations."""
    topics = ["/tf"] + [f"/camera/{c}/calibration" for c in cameras]
    seen: dict[str, int] = {}
    frames: dict[int, dict] = {s: {} for s in steps}
    intrinsics: dict[int, dict] = {s: {} for s in steps}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages(topics=topics):
            step = seen.get(channel.topic, 0)
            seen[channel.topic] = step + 1
            if step not in steps:
                continue
            if channel.topic == "/tf":
                for t in decoded.transforms:
                    frames[step][t.child_frame_id] = t
            else:
                intrinsics[step][decoded.frame_id] = list(decoded.K)
    out: dict[int, dict] = {}
    for step in steps:
        out[step] = {}
        for camera in cameras:
            t = frames[step][camera]
            out[step][camera] = {
                "K": intrinsics[step][camera],
                "translation": [t.translation.x, t.translation.y, t.translation.z],
                "rotation": [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w],
            }
    return out


def test_every_demo_shows_the_pad_at_its_goal_and_ends_with_the_box_on_it(twenty_demos):
    store = data.DemoStore(twenty_demos)
    demos = store.demos()
    goals = np.array([store.states(d)["goal_position"][0] for d in range(len(demos))])
    assert np.ptp(goals[:, :2], axis=0).max() > 0.15, "the goals should be spread out"
    counts = []
    for d, info in enumerate(demos):
        states = store.states(d)
        last = info["steps"] - 1
        assert states["success"][last], f"demo {d} does not end with the box on the goal"
        calibrations = _recorded_calibrations(
            pathlib.Path(twenty_demos) / f"demo_{info['index']:05d}.mcap", {0, last}
        )
        for step in (0, last):
            for camera in CAMERAS:
                seen = check_image(
                    store.read_frame(d, step, camera),
                    calibrations[step][camera],
                    states["box_position"][step],
                    states["goal_position"][step],
                    f"demo {d} (seed {info['seed']}), step {step}, {camera}",
                )
                counts.append(seen)
                if camera != "wrist":  # fixed cameras frame the whole workspace
                    assert seen[0] == 2, f"demo {d}, step {step}, {camera}: {seen}"
    assert_mostly_visible(counts, f"{SEEDS} demos")


def test_random_cameras_are_recorded_per_demo_and_show_the_pad_and_the_box(tmp_path):
    # #28: cameras at viewpoints drawn per demo, recorded like the fixed ones.
    out = tmp_path / "random"
    data.generate(
        out, demos=4, resolution=RES, seed=300, jobs=2, splits=(1, 0, 0), robot_urdf=None,
        progress=False, random_cameras=3,
    )  # fmt: skip
    store = data.DemoStore(str(out))
    random = ["random0", "random1", "random2"]
    assert store.cameras == CAMERAS + random
    assert data.manifest(store)["scene"]["random_cameras"]["count"] == 3
    counts, eyes = [], []
    for d, info in enumerate(store.demos()):
        states, last = store.states(d), info["steps"] - 1
        calibrations = _recorded_calibrations(
            out / f"demo_{info['index']:05d}.mcap", {0, last}, random
        )
        eyes.append([calibrations[0][c]["translation"] for c in random])
        for step in (0, last):
            for camera in random:
                assert calibrations[step][camera] == calibrations[0][camera], "it moved"
                counts.append(
                    check_image(
                        store.read_frame(d, step, camera),
                        calibrations[step][camera],
                        states["box_position"][step],
                        states["goal_position"][step],
                        f"demo {d}, step {step}, {camera}",
                    )  # fmt: skip
                )
    assert len({tuple(map(tuple, e)) for e in eyes}) == 4, "each demo draws its own viewpoints"
    assert sum(n for n, _ in counts) >= 0.75 * 2 * len(counts), "the random views miss the task"
    assert_mostly_visible(counts, "random cameras")


def test_the_manifest_records_the_generator_and_old_data_sets_are_refused(twenty_demos, tmp_path):
    store = data.DemoStore(twenty_demos)
    assert data.manifest(store)["generator_version"] == clfd._native.GENERATOR_VERSION >= 1
    data.check_generator(store)  # current: accepted
    old = tmp_path / "old"
    old.mkdir()
    for f in pathlib.Path(twenty_demos).glob("demo_0000[01].mcap"):
        (old / f.name).symlink_to(f)
    manifest = json.loads((pathlib.Path(twenty_demos) / "manifest.json").read_text())
    del manifest["generator_version"]  # as written before #27
    (old / "manifest.json").write_text(json.dumps(manifest))
    stale = data.DemoStore(str(old))
    with pytest.raises(clfd.DataError, match=r"generator version 0.*goal pad.*regenerate"):
        data.check_generator(stale)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(data.ALLOW_STALE_DATA, "1")
        data.check_generator(stale)
    # Resuming generation into it is refused too, naming the versions.
    with pytest.raises(clfd.DataError, match=r"generator version 0, this build makes version"):
        data.generate(
            old, demos=SEEDS, resolution=RES, cameras=CAMERAS, seed=100, splits=(1, 0, 0),
            robot_urdf=None, progress=False,
        )  # fmt: skip


def test_the_sim_draws_each_reset_and_restore_where_its_state_says():
    sim = clfd._native.Sim(robot_urdf=None)

    counts: list[tuple[int, int]] = []

    def check(label: str) -> int:
        state = sim.state()
        images = sim.render(CAMERAS, RES)
        calibrations = sim.camera_calibrations(RES)
        now = [
            check_image(
                image,
                calibrations[camera],
                state["box_position"],
                state["goal_position"],
                f"{label}, {camera}",
            )  # fmt: skip
            for camera, image in zip(CAMERAS, images, strict=True)
        ]
        counts.extend(now)
        return sum(n for n, _ in now)

    goals = []
    for seed in range(SEEDS):
        goals.append(sim.reset(seed)["goal_position"])
        assert check(f"reset to seed {seed}") >= 8
    assert np.ptp(np.array(goals)[:, :2], axis=0).max() > 0.15
    sim.reset(3)
    snapshot = sim.snapshot()
    sim.reset(11)
    check("seed 11")
    sim.restore(snapshot)
    check("seed 3 restored after seed 11")
    demo = sim.scripted_demo(5)
    assert demo["success"]
    check("seed 5 at the end of its scripted demo")
    assert_mostly_visible(counts, "the sim's resets and restores")
    with pytest.raises(clfd.InvalidInputError):
        sim.camera_calibrations(0)


def test_the_env_draws_the_pad_of_each_scene_it_resets_to(small_demos):
    from clfd.env import TRAINING_SEEDS, PandaPickPlaceEnv

    env = PandaPickPlaceEnv(
        small_demos, goal="box", stage="place", scenes="scripted", camera="front",
        robot_urdf=None, max_steps=5, render_mode="rgb_array",
    )  # fmt: skip
    goals, counts = [], []
    for k in range(4):
        env.reset(options={"seed": TRAINING_SEEDS + 3 * k})
        state = env.sim.state()
        goals.append(state["goal_position"])
        image = env.render()
        assert image is not None
        calibration = env.sim.camera_calibrations(len(image))["front"]
        args = (state["box_position"], state["goal_position"])
        counts.append(check_image(image, calibration, *args, f"env scene {k}"))
        assert counts[-1][0] == 2
    assert_mostly_visible(counts, "4 env scenes")
    assert np.ptp(np.array(goals)[:, :2], axis=0).max() > 0.1
