"""The demo store from Python: reading, interop with the official MCAP reader, resume, workers."""

from __future__ import annotations

import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import clfd
import numpy as np
import pytest
from clfd import data
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from .conftest import TINY


def test_store_lists_demos_splits_and_reads_frames(tiny_demos):
    store = data.DemoStore(tiny_demos)
    assert len(store) == 3
    assert store.cameras == TINY["cameras"]
    demos = store.demos()
    assert [d["split"] for d in demos] == ["train", "val", "test"]
    assert all(d["success"] and d["has_robot_state"] for d in demos)
    frame = store.read_frame(0, 0, "front")
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    batch = store.read_batch([0, 1, 2, 0], [0, 5, 7, 0], ["front", "wrist", "top", "front"])
    assert batch.shape == (4, 32, 32, 3)
    np.testing.assert_array_equal(batch[0], frame)
    np.testing.assert_array_equal(batch[3], frame)
    assert data.manifest(store)["format_version"] == 1


def test_states_have_one_row_per_step_and_label_pick_then_place(tiny_demos):
    store = data.DemoStore(tiny_demos)
    for i, demo in enumerate(store.demos()):
        states = store.states(i)
        steps = demo["steps"]
        assert states["joint_positions"].shape == (steps, 7)
        assert states["action"].shape == (steps, 8)
        stage = states["stage"]
        boundary = demo["stage_boundary"]
        assert (stage[:boundary] == 0).all() and (stage[boundary:] == 1).all()
        assert states["success"][-1]


def test_every_message_decodes_with_the_official_mcap_reader(tiny_demos):
    store = data.DemoStore(tiny_demos)
    origin = data.manifest(store)["time_origin_ns"]
    path = pathlib.Path(tiny_demos) / "demo_00000.mcap"
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if channel.topic == "/camera/front/image" and message.log_time == origin:
                assert decoded.encoding == "rgb8" and (decoded.width, decoded.height) == (32, 32)
                ours = store.read_frame(0, 0, "front")
                assert bytes(decoded.data) == ours.tobytes()
            if channel.topic == "/robot/joint_states" and message.log_time == origin:
                assert [j.name for j in decoded.joints][:2] == ["panda_joint1", "panda_joint2"]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    steps = store.demos()[0]["steps"]
    assert schemas["/camera/front/image"] == "foxglove.RawImage"
    assert schemas["/robot/joint_states"] == "foxglove.JointStates"
    assert schemas["/box/pose"] == "foxglove.PoseInFrame"
    assert schemas["/task/state"] == "clfd.TaskState"
    assert all(n == steps for n in counts.values()), counts
    assert schemas["/camera/front/calibration"] == "foxglove.CameraCalibration"
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert metadata["clfd.demo"]["split"] == "train"
    assert int(metadata["clfd.demo"]["time_origin_ns"]) == origin


def test_foxglove_can_place_the_cameras_and_the_box_and_shows_a_real_date(tiny_demos):
    # Regression test for #18: no calibrations, no transforms, log times from 1970.
    store = data.DemoStore(tiny_demos)
    manifest = data.manifest(store)
    origin = manifest["time_origin_ns"]
    assert origin > 1_700_000_000 * 10**9, "the time origin is the generation's wall clock"
    hz = manifest["control_hz"]
    first: dict[str, object] = {}
    times: dict[str, list[int]] = {}
    with open(pathlib.Path(tiny_demos) / "demo_00000.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            times.setdefault(channel.topic, []).append(message.log_time)
            first.setdefault(channel.topic, decoded)
    steps = store.demos()[0]["steps"]
    # Simulated time stays: log time minus the origin is step / control rate.
    expected = [origin + round(s * 1e9 / hz) for s in range(steps)]
    assert max(abs(a - b) for a, b in zip(times["/tf"], expected, strict=True)) <= 1
    tf = {t.child_frame_id: t for t in first["/tf"].transforms}
    assert {"box", "goal", "panda_hand", "panda_link0", *TINY["cameras"]} <= set(tf)
    assert {t.parent_frame_id for t in tf.values()} == {"world"}
    box = tf["box"].translation
    np.testing.assert_allclose([box.x, box.y, box.z], store.states(0)["box_position"][0], atol=1e-6)
    # The box's centre through the front camera's transform and calibration lands on red.
    calibration = first["/camera/front/calibration"]
    assert calibration.frame_id == "front" and (calibration.width, calibration.height) == (32, 32)
    camera = tf["front"]
    q = camera.rotation
    x, y, z, w = q.x, q.y, q.z, q.w
    rotation = np.array(  # camera-to-world
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    eye = np.array([camera.translation.x, camera.translation.y, camera.translation.z])
    p = rotation.T @ (np.array([box.x, box.y, box.z]) - eye)
    k = np.array(calibration.K).reshape(3, 3)
    u, v, _ = k @ (p / p[2])
    image = store.read_frame(0, 0, "front").astype(int)
    col, row = round(u), round(v)
    patch = image[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2].reshape(-1, 3)
    red = (patch[:, 0] > 60) & (patch[:, 0] > 2 * patch[:, 1]) & (patch[:, 0] > 2 * patch[:, 2])
    assert red.any(), f"no red around ({u:.1f}, {v:.1f}): {patch.tolist()}"


def test_frames_are_read_the_same_from_dataloader_workers(tiny_demos):
    import torch

    store = data.DemoStore(tiny_demos)

    class Frames(torch.utils.data.Dataset):
        def __len__(self):
            return 8

        def __getitem__(self, i):
            return torch.from_numpy(store.read_batch([i % 3], [i], ["front"])[0])

    # Touch the native pool in the parent first: forked workers must not inherit it.
    store.read_batch([0, 1], [0, 1], ["front", "top"])
    loader = torch.utils.data.DataLoader(Frames(), batch_size=4, num_workers=2)
    got = torch.cat(list(loader)).numpy()
    want = np.stack([store.read_frame(i % 3, i, "front") for i in range(8)])
    np.testing.assert_array_equal(got, want)


def test_missing_camera_step_and_demo_are_value_errors(tiny_demos):
    store = data.DemoStore(tiny_demos)
    with pytest.raises(clfd.InvalidInputError, match='no camera "right"'):
        store.read_frame(0, 0, "right")
    with pytest.raises(clfd.InvalidInputError, match="step 100000 is out of range"):
        store.read_frame(0, 100_000, "front")
    with pytest.raises(clfd.InvalidInputError, match="demo 7 is out of range"):
        store.read_batch([7], [0], ["front"])
    with pytest.raises(FileNotFoundError):
        data.DemoStore("/nonexistent/data/set")


def test_negative_indices_and_batches_beyond_memory_were_crashes_now_invalid_input(tiny_demos):
    store = data.DemoStore(tiny_demos)
    with pytest.raises(clfd.InvalidInputError, match="step must not be negative, got -1"):
        store.read_frame(0, -1, "front")  # was OverflowError
    with pytest.raises(clfd.InvalidInputError, match="demo must not be negative"):
        store.read_batch([-2], [0], ["front"])
    with pytest.raises(clfd.InvalidInputError, match="demo must not be negative"):
        store.states(-1)
    # A batch larger than the machine's memory aborted the process in its allocation.
    meminfo = pathlib.Path("/proc/meminfo").read_text().split()
    available = int(meminfo[meminfo.index("MemAvailable:") + 1]) * 1024
    n = available // (store.width * store.height * 3) + 1
    with pytest.raises(clfd.InvalidInputError, match="more than the .* available"):
        store.read_batch([0] * n, [0] * n, ["front"] * n)


def test_a_corrupt_file_is_a_data_error_naming_it_and_verify_reports_it(tiny_demos, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_demos, copy)
    victim = copy / "demo_00001.mcap"
    victim.write_bytes(victim.read_bytes()[:5000])
    with pytest.raises(clfd.DataError, match="demo_00001.mcap.*truncated"):
        data.DemoStore(copy)
    problems = data.verify(copy)
    assert [pathlib.Path(p).name for p, _ in problems] == ["demo_00001.mcap"]
    assert data.verify(tiny_demos) == []


def test_a_killed_generation_resumes_and_matches_an_uninterrupted_one(tmp_path, monkeypatch):
    args = ["--demos", "3", "--res", "24", "--cameras", "front,top", "--jobs", "1"]
    cli = [sys.executable, "-m", "clfd.cli", "gen-demos"]
    # Log times start at the data set's creation; the two data sets get one origin so their
    # files can be compared byte for byte (a resume keeps its manifest's origin anyway).
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1797292800")
    whole = tmp_path / "whole"
    subprocess.run([*cli, "--out", str(whole), *args], check=True, capture_output=True)

    killed = tmp_path / "killed"
    proc = subprocess.Popen([*cli, "--out", str(killed), *args], stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (killed / "demo_00000.mcap").exists() and time.time() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = sorted(p.name for p in killed.glob("demo_*.mcap"))
    assert done_before and len(done_before) < 3, done_before
    subprocess.run([*cli, "--out", str(killed), *args], check=True, capture_output=True)
    assert not list(killed.glob("*.partial"))
    for name in ["demo_00000.mcap", "demo_00001.mcap", "demo_00002.mcap"]:
        assert (killed / name).read_bytes() == (whole / name).read_bytes(), name
    assert data.verify(killed) == []


def test_generation_with_other_settings_into_the_same_directory_is_refused(tiny_demos):
    # The message used to list every setting that might differ; it names the ones that do.
    with pytest.raises(clfd.DataError, match=r"other settings \(cameras: .*width: 32 -> 64"):
        data.generate(tiny_demos, demos=3, resolution=64, progress=False)


def test_the_default_robot_is_example_robot_data_s_panda_when_installed(monkeypatch):
    monkeypatch.delenv("CLFD_PANDA_URDF", raising=False)
    path = data.panda_urdf()
    assert path is not None and path.endswith("panda_description/urdf/panda.urdf")
    assert pathlib.Path(path).is_file()
    monkeypatch.setenv("CLFD_PANDA_URDF", "/somewhere/else.urdf")
    assert data.panda_urdf() == "/somewhere/else.urdf"


def test_the_manifest_records_the_robot_and_the_scene(tiny_demos, small_demos, monkeypatch):
    # #18: one robot per data set, said in its manifest.
    import hashlib

    monkeypatch.delenv("CLFD_PANDA_URDF", raising=False)
    real = data.manifest(data.DemoStore(tiny_demos))  # made with robot_urdf="auto"
    robot = real["robot"]
    assert robot["urdf"] == os.path.realpath(data.panda_urdf())
    assert robot["name"] == "panda"
    with open(robot["urdf"], "rb") as f:
        assert robot["urdf_sha256"] == hashlib.sha256(f.read()).hexdigest()
    assert real["scene"]["robot"]["urdf"] == robot["urdf"]
    assert real["scene"]["physics"]["control_hz"] == real["control_hz"]
    bundled = data.manifest(data.DemoStore(small_demos))["robot"]  # robot_urdf=None
    assert bundled["urdf"] is None and bundled["name"] == "panda_lowpoly"
    assert bundled == clfd._native.robot_info(None)


def test_an_unreadable_urdf_is_a_data_error_naming_it(tmp_path):
    with pytest.raises(clfd.DataError, match="no-such-robot.urdf"):
        data.generate(
            tmp_path / "x", demos=1, resolution=8, robot_urdf="/no-such-robot.urdf", progress=False
        )


def test_a_corrupt_manifest_is_a_data_error_for_readers_and_writers_alike(tiny_demos, tmp_path):
    # The image importer's writer read the manifest itself and called a corrupt one an
    # InvalidInputError; every reader now calls it a DataError (still a ValueError as well).
    copy = tmp_path / "copy"
    shutil.copytree(tiny_demos, copy)
    (copy / "manifest.json").write_text('{"format": "clfd-demos", "cameras": ')
    for open_it in (
        lambda: data.DemoStore(copy),
        lambda: clfd._native.ImageDemoWriter(str(copy), 9),
    ):
        with pytest.raises(clfd.DataError, match="manifest.json") as caught:
            open_it()
        assert isinstance(caught.value, OSError) and isinstance(caught.value, ValueError)


def test_generation_options_left_unset_take_the_rust_defaults():
    defaults = data.generate_defaults()
    assert defaults == {
        "demos": 150, "resolution": 128, "seed": 0, "jobs": 0, "shard": (0, 1),
        "splits": (100, 25, 25), "png": False, "progress": True,
    }  # fmt: skip
    help_text = subprocess.run(
        [sys.executable, "-m", "clfd.cli", "gen-demos", "--help"],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "200"},  # argparse wraps at the terminal's width
    ).stdout
    assert "(default: 150)" in help_text and "(default: 100/25/25)" in help_text


@pytest.mark.skipif(
    __import__("importlib").util.find_spec("triton") is None, reason="needs triton (torch's)"
)
def test_rendering_then_importing_torchvision_does_not_crash(tmp_path):
    # Rendering loads Mesa's llvmpipe and with it libLLVM-15; triton's own LLVM, loaded after
    # it by `import torchvision`, crashed in its static initialisers (SIGSEGV).
    script = (
        "import sys\n"
        "from clfd import data\n"
        "data.generate(sys.argv[1], demos=1, resolution=16, cameras=['front'], splits=(1, 0, 0),"
        " progress=False)\n"
        "import torchvision\n"
        "print('imported')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "demos")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert "imported" in done.stdout
