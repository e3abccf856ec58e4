"""LeRobotDataset v3.0 out (`clfd export-lerobot`) and in (`import-videos --layout lerobot`)."""

from __future__ import annotations

import json
import pathlib
import shutil
import warnings

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
import torchvision  # noqa: F401  (before the renderer runs: triton's import after it segfaults)
from clfd import DataError, InvalidInputError, cli, data, lerobot, video

CAMERAS = ["front", "wrist"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("data") / "demos"
    report = data.generate(
        out, demos=3, resolution=32, cameras=CAMERAS, splits=(1, 1, 1), robot_urdf=None,
        jobs=2, progress=False,
    )  # fmt: skip
    assert report["written"] == 3, report
    return str(out)


@pytest.fixture(scope="module")
def exported(demos: str, tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("lerobot") / "export"
    assert cli.main(["export-lerobot", demos, "--out", str(out)]) == 0
    return out


def test_export_follows_the_v3_layout(demos: str, exported: pathlib.Path) -> None:
    store = data.DemoStore(demos)
    listed = store.demos()
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 20 and info["robot_type"] == "panda_lowpoly"
    assert info["total_episodes"] == 3 and info["total_tasks"] == 1
    assert info["total_frames"] == sum(d["steps"] for d in listed)
    assert info["splits"] == {"train": "0:1", "val": "1:2", "test": "2:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    features = info["features"]
    assert features["observation.state"] == {
        "dtype": "float32",
        "shape": [9],
        "names": lerobot.STATE_NAMES,
    }
    assert features["action"]["shape"] == [8]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert features[key]["shape"] == [1], key
    for camera in CAMERAS:
        video = features[f"observation.images.{camera}"]
        assert video["dtype"] == "video" and video["shape"] == [32, 32, 3]
        assert video["info"]["video.fps"] == 20 and video["info"]["video.codec"] == "h264"

    frames = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert set(frames.column_names) == set(features) - {f"observation.images.{c}" for c in CAMERAS}
    assert frames.schema.field("observation.state").type.list_size == 9
    assert frames.column("index").to_pylist() == list(range(info["total_frames"]))
    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["split"] for e in episodes] == ["train", "val", "test"]
    assert [e["seed"] for e in episodes] == [d["seed"] for d in listed]
    assert [e["length"] for e in episodes] == [d["steps"] for d in listed]
    state = np.array(frames.column("observation.state").to_pylist(), dtype=np.float32)
    action = np.array(frames.column("action").to_pylist(), dtype=np.float32)
    for i, e in enumerate(episodes):
        a, b = e["dataset_from_index"], e["dataset_to_index"]
        assert b - a == e["length"]
        s = store.states(i)
        np.testing.assert_array_equal(state[a:b, :7], s["joint_positions"])
        np.testing.assert_array_equal(action[a : b - 1], s["action"][1:])  # the next action
    tasks = pq.read_table(exported / "meta/tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == [lerobot.DEFAULT_TASK]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]

    stats = json.loads((exported / "meta/stats.json").read_text())
    assert len(stats["observation.state"]["mean"]) == 9
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50",
                                    "q90", "q99"}  # fmt: skip
    assert np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)

    for camera in CAMERAS:
        key = f"observation.images.{camera}"
        with av.open(str(exported / f"videos/{key}/chunk-000/file-000.mp4")) as c:
            times = [f.time for f in c.decode(c.streams.video[0])]
        assert len(times) == info["total_frames"]
        for e in episodes:  # LeRobot looks an episode's frames up by time in the shared file
            start = e[f"videos/{key}/from_timestamp"]
            assert e[f"videos/{key}/to_timestamp"] == pytest.approx(start + e["length"] / 20)
            assert times[e["dataset_from_index"]] == pytest.approx(start, abs=1e-4)


def test_round_trip_keeps_demos_frames_cameras_and_splits(
    demos: str, exported: pathlib.Path, tmp_path: pathlib.Path
) -> None:
    back = tmp_path / "back"
    argv = ["import-videos", str(exported), "--out", str(back), "--layout", "lerobot"]
    assert cli.main([*argv, "--res", "32"]) == 0
    a, b = data.DemoStore(demos), data.DemoStore(str(back))
    assert b.cameras == CAMERAS and len(b) == len(a)
    for i, (da, db) in enumerate(zip(a.demos(), b.demos(), strict=True)):
        assert (db["steps"], db["split"]) == (da["steps"], da["split"])
        steps = list(range(da["steps"]))
        for camera in CAMERAS:
            x = a.read_batch([i] * len(steps), steps, [camera] * len(steps)).astype(int)
            y = b.read_batch([i] * len(steps), steps, [camera] * len(steps)).astype(int)
            error = np.abs(x - y).mean()
            assert error < 8, (i, camera, error)  # H.264 at 32 px, yuv420p chroma
            assert error < 0.8 * np.abs(x[10:] - y[:-10]).mean()  # and frame t is frame t

    again = lerobot.export(back, tmp_path / "again", progress=False)  # images only
    features = json.loads((tmp_path / "again/meta/info.json").read_text())["features"]
    assert again["episodes"] == 3 and "observation.state" not in features
    assert {f"observation.images.{c}" for c in CAMERAS} <= set(features)


WRITTEN_BY_LEROBOT = pathlib.Path(__file__).parent / "data" / "lerobot-0.4.4-written"


def test_a_data_set_written_by_lerobot_imports(tmp_path: pathlib.Path) -> None:
    """lerobot 0.4.4's own writer: AV1 video, per-episode stats columns, one split."""
    report = video.import_videos(WRITTEN_BY_LEROBOT, tmp_path / "out", layout="lerobot",
                                 resolution=32, progress=False)  # fmt: skip
    assert report["demos"] == 3
    store = data.DemoStore(str(tmp_path / "out"))
    assert store.cameras == ["left", "right"]
    assert sorted(d["split"] for d in store.demos()) == ["train", "train", "val"]  # drawn 8/1/1
    for i, demo in enumerate(store.demos()):
        episode, steps = demo["steps"] - 12, list(range(demo["steps"]))
        left = store.read_batch([i] * len(steps), steps, ["left"] * len(steps)).astype(int)
        right = store.read_batch([i] * len(steps), steps, ["right"] * len(steps)).astype(int)
        for t in steps:
            expected = np.zeros((32, 32, 3), int)
            expected[:, : 2 * t + 2] = 200
            expected[..., 1] = 40 * episode
            assert np.abs(left[t] - expected).mean() < 6, (episode, t)
            assert np.abs(right[t] - expected[:, ::-1]).mean() < 6, (episode, t)


def test_export_sets_the_video_size_where_pyav_19_wants_it(
    demos: str, tmp_path: pathlib.Path
) -> None:
    """PyAV 19 deprecates ``VideoStream.width``/``.height`` (set them on its codec context):
    the export must write no deprecation warning of its own."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lerobot.export(demos, tmp_path / "export", progress=False)
    ours = [w for w in caught if w.filename.endswith("lerobot.py")]
    assert not ours, [str(w.message) for w in ours]


def test_export_refuses_an_existing_out(demos: str, exported: pathlib.Path) -> None:
    with pytest.raises(InvalidInputError, match="exists"):
        lerobot.export(demos, exported)


def _broken_copy(exported: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
    copy = tmp_path / "broken"
    shutil.copytree(exported, copy)
    return copy


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("no info", "no meta/info.json"),
        ("info not json", "info.json is not JSON"),
        ("version 2.1", "codebase_version 'v2.1'"),
        ("truncated episodes", "file-000.parquet: unreadable parquet"),
        ("truncated video", "file-000.mp4"),
        ("missing video", "file-000.mp4: missing"),
    ],
)
def test_a_damaged_export_is_refused_naming_the_file(
    exported: pathlib.Path, tmp_path: pathlib.Path, damage: str, message: str
) -> None:
    src = _broken_copy(exported, tmp_path)
    info = src / "meta/info.json"
    episodes = src / "meta/episodes/chunk-000/file-000.parquet"
    mp4 = src / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    if damage == "no info":
        info.unlink()
    elif damage == "info not json":
        info.write_text(info.read_text()[:100])
    elif damage == "version 2.1":
        info.write_text(info.read_text().replace('"v3.0"', '"v2.1"'))
    elif damage == "truncated episodes":
        episodes.write_bytes(episodes.read_bytes()[:300])
    elif damage == "truncated video":
        mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    else:
        mp4.unlink()
    with pytest.raises(DataError, match=message):
        video.import_videos(src, tmp_path / "out", layout="lerobot", progress=False)


def test_the_cli_says_what_is_wrong_with_a_folder_that_is_no_lerobot_dataset(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "src").mkdir()
    argv = ["import-videos", str(tmp_path / "src"), "--out", str(tmp_path / "out")]
    assert cli.main([*argv, "--layout", "lerobot"]) == 2
    assert "not a LeRobotDataset (no meta/info.json)" in capsys.readouterr().err
