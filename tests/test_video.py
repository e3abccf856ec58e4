"""Importing multi-view recordings: every layout, content, training on the result, bad input."""

from __future__ import annotations

import pathlib
import warnings

import av
import matplotlib.image
import numpy as np
import pytest
from clfd import DataError, data
from clfd.config import TrainConfig
from clfd.evaluate import StageSet
from clfd.train import train
from clfd.video import import_videos

SIDE, FRAMES = 32, 24


def _scene(t: int, view: int, length: int = FRAMES) -> np.ndarray:
    """A red square moving left to right; view 1 sees it mirrored on another background."""
    image = np.zeros((SIDE, SIDE, 3), np.uint8)
    image[:] = (20, 60, 160) if view == 0 else (30, 140, 40)
    x = int(round(t / (length - 1) * (SIDE - 8)))
    if view == 1:
        x = SIDE - 8 - x
    image[12:20, x : x + 8] = (230, 30, 30)
    return image


def _write_video(path: pathlib.Path, frames: list[np.ndarray], rate: int = 15) -> None:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=rate)
        stream.width, stream.height, stream.pix_fmt = SIDE, SIDE, "yuv420p"
        stream.bit_rate = 2_000_000
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _make(root: pathlib.Path, layout: str, sequences: int = 5) -> pathlib.Path:
    for s in range(sequences):
        for view in range(2):
            frames = [_scene(t, view) for t in range(FRAMES)]
            if layout == "pouring":
                split = ["train", "train", "train", "val", "test"][s]
                folder = root / "videos" / split
                folder.mkdir(parents=True, exist_ok=True)
                _write_video(folder / f"pour{s}_view{view}.mov", frames)
            elif layout == "videos":
                folder = root / f"seq{s}"
                folder.mkdir(parents=True, exist_ok=True)
                _write_video(folder / f"cam{view}.mp4", frames)
            else:
                folder = root / f"seq{s}" / f"cam{view}"
                folder.mkdir(parents=True, exist_ok=True)
                for t, frame in enumerate(frames):
                    matplotlib.image.imsave(folder / f"{t:04d}.png", frame)
    return root


@pytest.mark.parametrize("layout", ["pouring", "videos", "frames"])
def test_each_layout_imports_with_its_frames_and_pixels(tmp_path, layout):
    src = _make(tmp_path / "src", layout)
    out = tmp_path / "store"
    report = import_videos(
        src, out, layout=layout, resolution=SIDE, splits=(3, 1, 1), progress=False
    )
    assert report["demos"] == 5 and report["frames"] == 5 * FRAMES * 2
    store = data.DemoStore(str(out))
    assert store.cameras == ["view0", "view1"] and len(store) == 5
    demos = store.demos()
    assert [d["steps"] for d in demos] == [FRAMES] * 5
    assert sorted(d["split"] for d in demos) == ["test", "train", "train", "train", "val"]
    assert not any(d["has_robot_state"] for d in demos)
    # Logged from the import, not from 1970, so Foxglove shows a real date (#31).
    assert data.manifest(store)["time_origin_ns"] > 1_700_000_000 * 10**9
    for t in (0, FRAMES // 2, FRAMES - 1):
        for view in (0, 1):
            got = store.read_frame(0, t, f"view{view}").astype(int)
            expected = _scene(t, view).astype(int)
            if layout == "frames":  # PNG is lossless
                np.testing.assert_array_equal(got, expected)
            else:  # mpeg4 is lossy: close on average, and the square where it should be
                assert np.abs(got - expected).mean() < 8, (t, view)
                redness = got[16, :, 0] - got[16, :, 2]
                centre = np.flatnonzero(expected[16, :, 0] == 230).mean()
                assert abs(np.flatnonzero(redness > 100).mean() - centre) <= 1.5
    with pytest.raises(ValueError, match="images only"):
        store.states(0)
    # A rerun keeps what is there.
    assert (
        import_videos(src, out, layout=layout, resolution=SIDE, splits=(3, 1, 1), progress=False)[
            "skipped"
        ]
        == 5
    )


def test_training_and_evaluation_run_on_imported_video_and_stage_paths_refuse(tmp_path):
    src = _make(tmp_path / "src", "frames")
    out = tmp_path / "store"
    import_videos(src, out, layout="frames", resolution=SIDE, splits=(3, 1, 1), progress=False)
    result = train(
        TrainConfig(
            data=str(out), out=str(tmp_path / "run"), epochs=1, batch_size=8, progress=False
        )
    )
    assert np.isfinite(result.best_alignment_error)
    store = data.DemoStore(str(out))
    with pytest.raises(ValueError, match="no robot state"):
        StageSet.draw(store, images=40, test_images=8)
    from clfd.env import PandaPickPlaceEnv

    with pytest.raises(ValueError, match="no robot state"):
        PandaPickPlaceEnv(
            str(out), goal="box", camera="view0", robot_urdf=None, goal_split="test", scenes="demos"
        )


def test_import_resumed_with_another_seed_mixed_splits_now_refused(tmp_path):
    # A resume with another --seed drew other splits for the demos not yet written: one
    # sequence landed in train and test, two were lost. The settings are recorded and checked.
    src = _make(tmp_path / "src", "frames", sequences=6)
    out = tmp_path / "store"
    first = import_videos(src, out, layout="frames", resolution=SIDE, splits=(4, 1, 1), seed=0,
                          progress=False)  # fmt: skip
    (out / "demo_00005.mcap").unlink()  # as if killed before the last demo
    with pytest.raises(DataError, match="other settings.*seed: 0 -> 1"):
        import_videos(src, out, layout="frames", resolution=SIDE, splits=(4, 1, 1), seed=1,
                      progress=False)  # fmt: skip
    again = import_videos(src, out, layout="frames", resolution=SIDE, splits=(4, 1, 1), seed=0,
                          progress=False)  # fmt: skip
    assert again["skipped"] == first["demos"] - 1
    assert len(data.DemoStore(str(out))) == first["demos"]


def test_views_of_different_length_are_trimmed_or_refused(tmp_path, caplog):
    src = tmp_path / "src"
    for s in range(3):
        for view, n in ((0, FRAMES), (1, FRAMES - 1 if s == 0 else FRAMES)):
            folder = src / f"seq{s}"
            folder.mkdir(parents=True, exist_ok=True)
            _write_video(folder / f"cam{view}.mp4", [_scene(t, view) for t in range(n)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a log line now, not a UserWarning with a source line
        report = import_videos(src, tmp_path / "a", layout="videos", resolution=16, progress=False)
    assert report["trimmed"] == ["seq0"]
    lines = [r for r in caplog.records if r.name == "clfd.video"]
    assert [r.levelname for r in lines] == ["WARNING"]
    assert lines[0].getMessage() == "sequence seq0: views have [24, 23] frames; trimmed to 23"
    with pytest.raises(DataError, match="seq0: its views have"):
        import_videos(
            src, tmp_path / "b", layout="videos", resolution=16, tolerance=0.01, progress=False
        )


def test_bad_input_names_the_file(tmp_path):
    src = _make(tmp_path / "src", "videos", sequences=2)
    (src / "seq1" / "cam1.mp4").write_bytes(b"not a video at all" * 100)
    with pytest.raises(DataError, match="cam1.mp4: unreadable video"):
        import_videos(src, tmp_path / "out", layout="videos", resolution=16, progress=False)
    (src / "seq1" / "cam1.mp4").unlink()
    with pytest.raises(DataError, match="different numbers of views"):
        import_videos(src, tmp_path / "out2", layout="videos", resolution=16, progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no sequences found"):
        import_videos(tmp_path / "empty", tmp_path / "out3", layout="pouring", progress=False)
