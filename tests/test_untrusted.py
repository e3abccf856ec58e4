"""Data sets from elsewhere are untrusted input (#33): no path escapes, no format strings,
bounded memory, no hangs, one error line. Each case was found with a crafted input and failed
on the code before this test; the manifest's cases are in
crates/clfd-data/tests/issue_33_untrusted_manifests.rs."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import struct
import subprocess
import sys
import zlib

import av
import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torchvision  # noqa: F401  (before the renderer runs: triton's import after it segfaults)
from clfd import DataError, InvalidInputError, cli, data, rundir, video

SIDE = 32


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A LeRobotDataset of 3 episodes and 2 cameras, exported by clfd."""
    root = tmp_path_factory.mktemp("untrusted")
    demos = root / "demos"
    report = data.generate(
        demos, demos=3, resolution=SIDE, cameras=["front", "wrist"], splits=(1, 1, 1),
        robot_urdf=None, jobs=2, progress=False,
    )  # fmt: skip
    assert report["written"] == 3
    assert cli.main(["export-lerobot", str(demos), "--out", str(root / "export")]) == 0
    return root / "export"


def _copy(exported: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
    src = tmp_path / "dataset"
    shutil.copytree(exported, src)
    return src


def _edit_info(src: pathlib.Path, **changes) -> None:
    path = src / "meta/info.json"
    info = json.loads(path.read_text())
    info.update(changes)
    path.write_text(json.dumps(info))


def _edit_episodes(src: pathlib.Path, column: str, values: list) -> None:
    path = src / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    table = table.set_column(i, column, pa.array(values))
    pq.write_table(table, path)


def _import(src: pathlib.Path, out: pathlib.Path, capsys) -> str:
    """Runs the CLI's import; returns its one error line (and checks it is one)."""
    code = cli.main(["import-videos", str(src), "--out", str(out), "--layout", "lerobot"])
    err = [x for x in capsys.readouterr().err.splitlines() if x and not x.startswith("import:")]
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("clfd import-videos: error: "), err
    return err[0]


def test_a_video_path_outside_the_data_set_is_refused(exported, tmp_path, capsys):
    # Both imported every frame from mp4 files outside DIR and exited 0.
    src = _copy(exported, tmp_path)
    outside = tmp_path / "outside"
    shutil.copytree(src / "videos", outside / "videos")
    template = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    for path in ("../outside/" + template, str(outside) + "/" + template.removeprefix("videos")):
        _edit_info(src, video_path=path)
        assert "points outside" in _import(src, tmp_path / "out", capsys)
        assert not (tmp_path / "out").exists()
    _edit_info(src, video_path=template)
    link = src / "videos/observation.images.front/chunk-000/file-000.mp4"
    link.unlink()
    link.symlink_to(outside / "videos/observation.images.front/chunk-000/file-000.mp4")
    assert "points outside" in _import(src, tmp_path / "out", capsys)


@pytest.mark.parametrize(
    "template",
    [
        "videos/{video_key.__class__.__name__}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "videos/{video_key}/chunk-{chunk_index:>2000000000}/file-{file_index:03d}.mp4",
        "videos/{video_key}/{secret}/file-{file_index:03d}.mp4",
    ],
)
def test_the_path_template_is_filled_not_evaluated(exported, tmp_path, capsys, template):
    # The first was evaluated; the second took 10.5 GB and 220 s building a 2 GB string.
    src = _copy(exported, tmp_path)
    _edit_info(src, video_path=template)
    line = _import(src, tmp_path / "out", capsys)
    assert "info.json" in line and "template" in line and len(line) < 400, line


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda s: _edit_info(s, features={"observation.images.front": "video"}), "feature"),
        (lambda s: _edit_info(s, splits=["0:1", "1:2"]), "'splits' is not an object"),
        (lambda s: _edit_info(s, fps=1e39), "fps is 1e+39"),
        (
            lambda s: _edit_episodes(s, "episode_index", [0, None, 2]),
            "episode_index is 'None', not an integer",
        ),
        (
            lambda s: _edit_episodes(
                s, "videos/observation.images.front/from_timestamp", ["0", "1", "2"]
            ),
            "from_timestamp is '0', not a number",
        ),
        (
            lambda s: _edit_episodes(
                s, "videos/observation.images.front/to_timestamp", [1e300, 2.0, 3.0]
            ),
            "outside",
        ),
    ],
)
def test_malformed_metadata_is_one_line_not_a_traceback(
    exported, tmp_path, capsys, damage, message
):
    # AttributeError, TypeError and OverflowError tracebacks.
    src = _copy(exported, tmp_path)
    damage(src)
    line = _import(src, tmp_path / "out", capsys)
    assert message in line, line


def test_overlapping_or_overlong_episode_spans_are_refused(exported, tmp_path, capsys):
    # to_timestamp 10^12 silently imported overlapping episodes (3552 frames instead of 1444).
    src = _copy(exported, tmp_path)
    column = "videos/observation.images.front/to_timestamp"
    ends = pq.read_table(src / "meta/episodes/chunk-000/file-000.parquet")[column].to_pylist()
    _edit_episodes(src, column, [ends[0] + 1.0, *ends[1:]])
    assert "episodes 0 and 1 overlap" in _import(src, tmp_path / "out", capsys)
    _edit_episodes(src, column, [*ends[:2], ends[2] + 100.0])
    assert "ends after the video's" in _import(src, tmp_path / "out", capsys)


def test_a_planted_partial_settings_link_is_not_written_through(exported, tmp_path, capsys):
    # The import overwrote the file the link pointed to.
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "out"
    out.mkdir()
    (out / "import-settings.json.partial").symlink_to(victim)
    src = _copy(exported, tmp_path)
    assert cli.main(["import-videos", str(src), "--out", str(out), "--layout", "lerobot"]) == 0
    assert victim.read_text() == "keep me"
    assert json.loads((out / "import-settings.json").read_text())["layout"] == "lerobot"


def _png_header_only(path: pathlib.Path, width: int, height: int) -> None:
    """A PNG whose header claims ``width x height`` pixels (a few hundred bytes)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\0" * 64)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")
    )


def _frames_layout(root: pathlib.Path) -> pathlib.Path:
    for s in range(3):
        for view in range(2):
            folder = root / f"seq{s}" / f"cam{view}"
            folder.mkdir(parents=True)
            for t in range(4):
                image = np.full((SIDE, SIDE, 3), 40 * t + view, np.uint8)
                from PIL import Image

                Image.fromarray(image).save(folder / f"{t:04d}.png")
    return root


def test_an_image_claiming_12000_by_12000_pixels_is_refused_before_decoding(tmp_path):
    # One 445 KB PNG took 5.8 GB.
    src = _frames_layout(tmp_path / "frames")
    _png_header_only(src / "seq1/cam0/0002.png", 12000, 12000)
    with pytest.raises(DataError, match=r"0002.png: 12000 x 12000 pixels"):
        video.import_videos(src, tmp_path / "out", layout="frames", resolution=16, progress=False)
    assert not list((tmp_path / "out").glob("*.partial"))


def test_a_fifo_named_like_a_video_or_image_is_refused_not_waited_on(tmp_path):
    # av.open on it hung the import forever.
    src = _frames_layout(tmp_path / "frames")
    os.unlink(src / "seq0/cam1/0001.png")
    os.mkfifo(src / "seq0/cam1/0001.png")
    videos = tmp_path / "videos"
    for s in range(2):
        (videos / f"seq{s}").mkdir(parents=True)
        for view in range(2):
            _write_video(videos / f"seq{s}/cam{view}.mp4", 4)
    os.unlink(videos / "seq1/cam0.mp4")
    os.mkfifo(videos / "seq1/cam0.mp4")
    code = (
        "import sys; from clfd import video, DataError\n"
        "try:\n"
        "    video.import_videos(sys.argv[1], sys.argv[2], layout=sys.argv[3], resolution=16,"
        " progress=False)\n"
        "except DataError as e:\n"
        "    print(e)\n"
    )
    for root, layout in ((src, "frames"), (videos, "videos")):
        out = tmp_path / f"out-{layout}"
        done = subprocess.run(
            [sys.executable, "-c", code, str(root), str(out), layout],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert "not a regular file" in done.stdout, (done.stdout, done.stderr)


def _write_video(path: pathlib.Path, frames: int, rate: int = 15) -> None:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=rate)
        stream.width, stream.height, stream.pix_fmt = SIDE, SIDE, "yuv420p"
        for t in range(frames):
            image = np.full((SIDE, SIDE, 3), (t * 7) % 256, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_a_long_recording_is_streamed_not_held(tmp_path):
    # --res 128 of 2 x 20,000 frames took 5.6 GB: every frame was held before any was written.
    code = (
        "import resource, sys; from clfd import video\n"
        "video.import_videos(sys.argv[1], sys.argv[2], layout='videos', resolution=128,"
        " progress=False)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)\n"
    )
    peaks = {}
    for frames in (50, 3000):  # held, 3000 frames of 2 views at 128 px are 295 MB
        src = tmp_path / f"src-{frames}"
        for s in range(2):
            (src / f"seq{s}").mkdir(parents=True)
            for view in range(2):
                _write_video(src / f"seq{s}/cam{view}.mp4", frames if s == 0 else 4)
        done = subprocess.run(
            [sys.executable, "-c", code, str(src), str(tmp_path / f"out-{frames}")],
            capture_output=True, text=True, timeout=600, check=True,
        )  # fmt: skip
        peaks[frames] = int(done.stdout.split()[-1])
    store = data.DemoStore(str(tmp_path / "out-3000"))
    assert max(d["steps"] for d in store.demos()) == 3000
    assert peaks[3000] - peaks[50] < 120, peaks  # MiB


def test_exports_refuse_a_folder_they_did_not_make_and_a_second_writer(exported, tmp_path):
    # exp.partial/ of the user's was deleted silently; two exports at once failed with an
    # ffmpeg or a bare [Errno 2] error.
    demos = tmp_path / "demos"
    data.generate(demos, demos=2, resolution=SIDE, cameras=["front"], splits=(1, 1, 0),
                  robot_urdf=None, jobs=1, progress=False)  # fmt: skip
    out = tmp_path / "exp"
    mine = tmp_path / "exp.partial"
    mine.mkdir()
    (mine / "thesis.tex").write_text("keep me")
    with pytest.raises(InvalidInputError, match="exp.partial exists and is not what a killed"):
        from clfd import lerobot

        lerobot.export(str(demos), out, progress=False)
    assert (mine / "thesis.tex").read_text() == "keep me"
    shutil.rmtree(mine)
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from clfd import rundir\n"
         "with rundir.exclusive(sys.argv[1], 'clfd export-lerobot'):\n"
         "    print('held', flush=True); time.sleep(600)\n", str(mine)],
        stdout=subprocess.PIPE,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == b"held"
        with pytest.raises(DataError, match=rf"pid {holder.pid}, clfd export-lerobot"):
            lerobot.export(str(demos), out, progress=False)
    finally:
        holder.kill()
        holder.wait()
    lerobot.export(str(demos), out, progress=False)  # a killed export's leftovers are ours
    assert not (out / rundir.LOCK_NAME).exists() and (out / "meta/info.json").exists()


def test_a_store_with_a_camera_named_like_a_path_exports_nothing(tmp_path, capsys):
    # `x/../../../ESCAPED` made export-lerobot write ESCAPED/chunk-000/file-000.mp4 beside it.
    demos = tmp_path / "demos"
    data.generate(demos, demos=1, resolution=SIDE, cameras=["front"], splits=(1, 0, 0),
                  robot_urdf=None, jobs=1, progress=False)  # fmt: skip
    manifest = json.loads((demos / "manifest.json").read_text())
    manifest["cameras"] = ["x/../../../ESCAPED"]
    (demos / "manifest.json").write_text(json.dumps(manifest))
    assert cli.main(["export-lerobot", str(demos), "--out", str(tmp_path / "a/b/exp")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a safe name" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


def test_the_env_after_a_refused_reset_and_with_bad_actions_or_steps(tmp_path):
    from clfd.env import ENV_ID

    demos = tmp_path / "demos"
    data.generate(demos, demos=3, resolution=SIDE, cameras=["front"], splits=(1, 1, 1),
                  robot_urdf=None, jobs=1, progress=False)  # fmt: skip
    env = gym.make(ENV_ID, demos=str(demos), goal="box", scenes="demos")
    with pytest.raises(gym.error.Error, match="Seed must be greater or equal to zero"):
        env.reset(seed=-1)
    env.reset(seed=0)  # every later step of a valid episode failed in the passive checker
    for _ in range(3):
        env.step(env.action_space.sample())
    with pytest.raises(InvalidInputError, match="action must be 5 numbers, got 'abc'"):
        env.step("abc")
    with pytest.raises(InvalidInputError, match="ee_step must be a positive number, got nan"):
        gym.make(ENV_ID, demos=str(demos), goal="box", ee_step=float("nan"))


# ----------------------------------------------------------------------------------------------
# Random mutations: whatever a field becomes, the command exits 0 or 2 with one error line,
# writes nothing outside --out, and finishes in seconds. CLFD_MUTATIONS=N runs N seeds of each
# (12 in make test; 120 of each passed when this was written).

_MUTANTS = [None, "", "x", "../../outside", "{video_key.__class__}", "{chunk_index:>99999}",
            -1, 0, 10**15, 1e300, float("nan"), True, [], {}, [1, "a"], {"a": None}]  # fmt: skip


def _mutate(tree, rng):
    """``tree`` (parsed JSON) with one value somewhere replaced by a mutant."""
    paths = []

    def walk(node, path):
        paths.append(path)
        children = (
            node.items()
            if isinstance(node, dict)
            else enumerate(node)
            if isinstance(node, list)
            else []
        )
        for key, child in children:
            walk(child, (*path, key))

    walk(tree, ())
    path = paths[1 + rng.integers(len(paths) - 1)]
    node = tree
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = _MUTANTS[rng.integers(len(_MUTANTS))]
    return tree


def _outside_untouched(root: pathlib.Path, before: set[str]) -> None:
    assert {p.name for p in root.iterdir()} <= before | {"out"}, sorted(root.iterdir())


@pytest.mark.parametrize("seed", range(int(os.environ.get("CLFD_MUTATIONS", "12"))))
def test_random_mutations_of_info_json(exported, tmp_path, capsys, seed):
    import time

    rng = np.random.default_rng(seed)
    src = _copy(exported, tmp_path)
    info = json.loads((src / "meta/info.json").read_text())
    for _ in range(1 + rng.integers(3)):
        info = _mutate(info, rng)
    (src / "meta/info.json").write_text(json.dumps(info))
    before = {p.name for p in tmp_path.iterdir()}
    started = time.perf_counter()
    code = cli.main(["import-videos", str(src), "--out", str(tmp_path / "out"), "--layout",
                     "lerobot"])  # fmt: skip
    err = [x for x in capsys.readouterr().err.splitlines() if x and not x.startswith("import:")]
    assert code in (0, 2) and time.perf_counter() - started < 60
    if code == 2:
        assert len(err) == 1 and err[0].startswith("clfd import-videos: error: "), err
    _outside_untouched(tmp_path, before)


@pytest.mark.parametrize("seed", range(int(os.environ.get("CLFD_MUTATIONS", "12"))))
def test_random_mutations_of_the_manifest(tmp_path_factory, tmp_path, capsys, seed):
    import time

    base = tmp_path_factory.getbasetemp() / "mutation-base"
    if not base.exists():
        data.generate(base, demos=2, resolution=SIDE, cameras=["front"], splits=(1, 1, 0),
                      robot_urdf=None, jobs=1, progress=False)  # fmt: skip
    rng = np.random.default_rng(seed)
    demos = tmp_path / "demos"
    shutil.copytree(base, demos)
    manifest = json.loads((demos / "manifest.json").read_text())
    for _ in range(1 + rng.integers(3)):
        manifest = _mutate(manifest, rng)
    (demos / "manifest.json").write_text(json.dumps(manifest))
    before = {p.name for p in tmp_path.iterdir()}
    for argv, command in (
        (["gen-demos", "--check", str(demos)], "gen-demos"),
        (["export-lerobot", str(demos), "--out", str(tmp_path / "out")], "export-lerobot"),
    ):
        started = time.perf_counter()
        code = cli.main(argv)
        err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("clfd ")]
        assert code in (0, 1, 2) and time.perf_counter() - started < 60, (argv, code)
        if code == 2:
            assert len(err) == 1 and err[0].startswith(f"clfd {command}: error: "), err
    _outside_untouched(tmp_path, before)


def test_a_full_disk_during_an_export_names_the_file(tmp_path, capsys):
    # [Errno 28] without the file, though the README promises it is named.
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    demos = tmp_path / "demos"
    data.generate(demos, demos=2, resolution=SIDE, cameras=["front"], splits=(1, 1, 0),
                  robot_urdf=None, jobs=1, progress=False)  # fmt: skip
    mount = tmp_path / "full"
    mount.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48k", "tmpfs", str(mount)])
    if mounted.returncode != 0:
        pytest.skip("this machine does not let us mount a tmpfs")
    try:
        assert cli.main(["export-lerobot", str(demos), "--out", str(mount / "exp")]) == 2
        err = [x for x in capsys.readouterr().err.splitlines() if x and not x.startswith("export:")]
        assert len(err) == 1 and err[0].startswith("clfd export-lerobot: error:"), err
        assert f"the disk is full writing {mount / 'exp'}" in err[0], err
    finally:
        subprocess.run(["umount", str(mount)], check=False)
