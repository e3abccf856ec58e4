"""LeRobotDataset (format v3.0, what ``lerobot`` 0.4 reads) in and out.

    clfd export-lerobot data/demos --out exports/clfd-lerobot
    clfd import-videos exports/clfd-lerobot --out data/back --layout lerobot --res 128

:func:`export` writes a demo store as a LeRobotDataset, laid out as LeRobot writes one::

    meta/info.json                 codebase_version "v3.0", fps, features, path templates, splits
    meta/stats.json                min, max, mean, std, count, q01..q99 of every feature
    meta/tasks.parquet             one task (pandas index: the task string; column task_index)
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, frame range, the
                                   video span of each camera, and our split, seed, success
    data/chunk-000/file-000.parquet            one row per step
    videos/observation.images.<camera>/chunk-000/file-000.mp4   every episode, one after another

Frame ``t`` of an episode holds ``observation.state`` (7 arm joint positions, 2 finger
positions), ``observation.environment_state`` (box position and quaternion xyzw, goal
position) and ``action``: the command sent after observing step ``t`` (7 joint velocities in
rad/s, gripper command in [-1, 1]), LeRobot's convention; our stores record the action that
*led to* a step, so the export shifts it by one and repeats the final action on the last
frame. Data sets of images only (imported video) export the images alone. Episodes go in
split order (train, val, test), so ``info.json``'s ``splits`` are episode ranges.

Videos are H.264 (yuv420p, a keyframe every 2 frames as LeRobot records, ``crf`` 18), which
LeRobot's torchcodec and PyAV backends and browsers decode. Everything is written into
``OUT.partial`` and renamed at the end: a killed export leaves no half data set at ``OUT``.

:func:`find_episodes` reads any LeRobotDataset v3.0 folder for ``clfd import-videos --layout
lerobot``: each episode becomes a demo, each video feature a camera (named after the key,
``observation.images.front`` -> ``front``); splits come from ``info.json`` when it names a
val or test split, else they are drawn. Robot state and actions are not imported: the demo
store's image-only demos have no place for them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import re
import shutil
from fractions import Fraction
from typing import Any

import numpy as np

from clfd import DataError, InvalidInputError, flags, inputs, rundir
from clfd.recording import Recording, video_duration

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_TASK",
    "ExportLerobotArgs",
    "export",
    "find_episodes",
    "run",
]

CODEBASE_VERSION = "v3.0"
DEFAULT_TASK = "pick the red box and place it on the green goal"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
_MAX_INFO_BYTES = 16 << 20
_MAX_SECONDS = 1e7  # about 116 days of video in one file
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
IMAGE_PREFIX = "observation.images."
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES
STATE_NAMES = [f"joint{i}.pos" for i in range(1, 8)] + ["finger1.pos", "finger2.pos"]
ENV_NAMES = ["box.x", "box.y", "box.z", "box.qx", "box.qy", "box.qz", "box.qw"] + [
    "goal.x",
    "goal.y",
    "goal.z",
]
ACTION_NAMES = [f"joint{i}.vel" for i in range(1, 8)] + ["gripper"]
_SPLIT_ORDER = {"train": 0, "val": 1, "test": 2}
_SPLIT_NAMES = {"train": "train", "val": "val", "valid": "val", "validation": "val", "test": "test"}


def export(
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    task: str = DEFAULT_TASK,
    crf: int = 18,
    progress: bool = True,
) -> dict[str, Any]:
    """Writes the demo store at ``data`` as a LeRobotDataset v3.0 at ``out``.

    Returns ``{"episodes", "frames", "cameras", "path"}``.

    Raises:
        InvalidInputError: ``out`` exists, an odd image size (yuv420p needs even sides), a
            store mixing demos with and without robot state.
        DataError: an unreadable store.
    """
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from clfd.data import DemoStore, manifest

    store = DemoStore(os.fspath(data))
    out = pathlib.Path(out)
    if out.exists():
        raise InvalidInputError(f"{out} exists; delete it or choose another --out")
    if store.width % 2 or store.height % 2:
        raise InvalidInputError(
            f"{store.path}: {store.width}x{store.height} images; yuv420p video needs even sides"
        )
    meta = manifest(store)
    fps = meta["control_hz"]
    if fps != int(fps):
        raise InvalidInputError(f"{store.path}: LeRobot needs an integer fps, got {fps}")
    fps = int(fps)
    # (position in store.demos(), demo) in split order
    demos = sorted(
        enumerate(store.demos()), key=lambda pd: (_SPLIT_ORDER[str(pd[1]["split"])], pd[0])
    )
    if not demos:
        raise DataError(f"{store.path}: no complete demos to export")
    with_state = {bool(d["has_robot_state"]) for _, d in demos}
    if len(with_state) > 1:
        raise InvalidInputError(f"{store.path}: some demos have robot state and some do not")
    with_state = with_state.pop()
    cameras = list(store.cameras)

    tmp = out.with_name(out.name + ".partial")
    if tmp.exists() and not (tmp / rundir.LOCK_NAME).is_file():
        raise InvalidInputError(
            f"{tmp} exists and is not what a killed clfd export-lerobot leaves; move it away "
            "or choose another --out"
        )
    with rundir.exclusive(tmp, "clfd export-lerobot"), rundir.writing(out):
        for leftover in tmp.iterdir():  # a killed export's, which held the same lock
            if leftover.name == rundir.LOCK_NAME:
                continue
            if leftover.is_dir() and not leftover.is_symlink():
                shutil.rmtree(leftover)
            else:
                leftover.unlink()
        for path in ("meta/episodes/chunk-000", "data/chunk-000"):
            (tmp / path).mkdir(parents=True)
        writers = {}
        for camera in cameras:
            path = tmp / VIDEO_PATH.format(
                video_key=IMAGE_PREFIX + camera, chunk_index=0, file_index=0
            )
            path.parent.mkdir(parents=True)
            container = av.open(str(path), "w")
            stream = container.add_stream("libx264", rate=fps, options={"g": "2", "crf": str(crf)})
            codec = stream.codec_context  # PyAV 19 deprecates setting these on the stream
            codec.width, codec.height, codec.pix_fmt = store.width, store.height, "yuv420p"
            writers[camera] = (container, stream)

        columns: dict[str, list[np.ndarray]] = {}
        episodes: list[dict[str, Any]] = []
        image_samples: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        total = 0
        for episode, (position, demo) in enumerate(
            tqdm(demos, desc="export", disable=not progress)
        ):
            steps = int(demo["steps"])
            frame = {
                "timestamp": (np.arange(steps) / fps).astype(np.float32),
                "frame_index": np.arange(steps, dtype=np.int64),
                "episode_index": np.full(steps, episode, dtype=np.int64),
                "index": np.arange(total, total + steps, dtype=np.int64),
                "task_index": np.zeros(steps, dtype=np.int64),
            }
            if with_state:
                s = store.states(position)
                frame["observation.state"] = np.concatenate(
                    [s["joint_positions"], s["finger_positions"]], axis=1
                )
                frame["observation.environment_state"] = np.concatenate(
                    [s["box_position"], s["box_rotation"], s["goal_position"]], axis=1
                )
                frame["action"] = np.concatenate([s["action"][1:], s["action"][-1:]])
            for key, value in frame.items():
                columns.setdefault(key, []).append(np.asarray(value, dtype=_numpy_dtype(value)))
            start = total / fps
            record: dict[str, Any] = {
                "episode_index": episode,
                "tasks": [task],
                "length": steps,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": total,
                "dataset_to_index": total + steps,
            }
            for camera in cameras:
                container, stream = writers[camera]
                images = store.read_batch([position] * steps, list(range(steps)), [camera] * steps)
                for t, image in enumerate(images):
                    video_frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                    video_frame.pts, video_frame.time_base = total + t, Fraction(1, fps)
                    container.mux(stream.encode(video_frame))
                image_samples[camera].append(images[:: max(1, steps // 20)])
                key = IMAGE_PREFIX + camera
                record[f"videos/{key}/chunk_index"] = 0
                record[f"videos/{key}/file_index"] = 0
                record[f"videos/{key}/from_timestamp"] = start
                record[f"videos/{key}/to_timestamp"] = (total + steps) / fps
            record.update(
                {
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                    "split": str(demo["split"]),
                    "seed": int(demo["seed"]),
                    "success": bool(demo["success"]),
                }
            )
            episodes.append(record)
            total += steps
        for container, stream in writers.values():
            container.mux(stream.encode())
            container.close()

        arrays = {key: np.concatenate(parts) for key, parts in columns.items()}
        table = pa.table({key: _arrow_column(value) for key, value in arrays.items()})
        pq.write_table(table, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        pq.write_table(
            pa.Table.from_pylist(episodes), tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        )
        _write_tasks(tmp / "meta/tasks.parquet", [task])

        features: dict[str, Any] = {}
        for key, value in arrays.items():
            names = {
                "observation.state": STATE_NAMES,
                "observation.environment_state": ENV_NAMES,
                "action": ACTION_NAMES,
            }.get(key)
            features[key] = {
                "dtype": str(value.dtype),
                "shape": list(value.shape[1:]) or [1],
                "names": names,
            }
        for camera in cameras:
            path = tmp / VIDEO_PATH.format(
                video_key=IMAGE_PREFIX + camera, chunk_index=0, file_index=0
            )
            features[IMAGE_PREFIX + camera] = {
                "dtype": "video",
                "shape": [store.height, store.width, 3],
                "names": ["height", "width", "channels"],
                "info": _video_info(path),
            }
        ranges: dict[str, list[int]] = {}
        for episode, (_, demo) in enumerate(demos):
            ranges.setdefault(str(demo["split"]), [episode, episode])[1] = episode + 1
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": meta.get("robot", {}).get("name"),
            "total_episodes": len(episodes),
            "total_frames": total,
            "total_tasks": 1,
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {split: f"{a}:{b}" for split, (a, b) in ranges.items()},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
        }
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=4))
        stats = {key: _stats(value) for key, value in arrays.items()}
        for camera, samples in image_samples.items():
            stats[IMAGE_PREFIX + camera] = _image_stats(np.concatenate(samples))
        (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=4))
        os.replace(tmp, out)
        (out / rundir.LOCK_NAME).unlink()
    return {"episodes": len(episodes), "frames": total, "cameras": cameras, "path": str(out)}


def _numpy_dtype(value: np.ndarray) -> type:
    if value.dtype.kind == "f":
        return np.float32
    if value.dtype.kind in "iub":
        return np.int64
    raise TypeError(f"no LeRobot dtype for {value.dtype}")


def _arrow_column(value: np.ndarray) -> Any:
    """A scalar column, or a fixed-size list per row (what ``datasets`` makes of a feature of
    shape ``(n,)``)."""
    import pyarrow as pa

    if value.ndim == 1:
        return pa.array(value)
    return pa.FixedSizeListArray.from_arrays(pa.array(value.reshape(-1)), value.shape[1])


def _write_tasks(path: pathlib.Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it (``DataFrame.to_parquet`` of a frame indexed
    by the task strings): pandas restores the index from the schema's ``pandas`` metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    index = "__index_level_0__"
    pandas_meta = {
        "index_columns": [index],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": index,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), index: pa.array(tasks)}
    ).replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(table, path)


def _video_info(path: pathlib.Path) -> dict[str, Any]:
    """The ``info`` of a video feature, as LeRobot's ``get_video_info`` reads it."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec_context.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False,
            # round(float()): PyAV 19 gives an AVRational, which has no __int__ (its Fraction did).
            "video.fps": round(float(stream.base_rate)),
            "video.channels": 3,
            "has_audio": False,
        }


def _stats(value: np.ndarray) -> dict[str, list[float]]:
    x = value.reshape(len(value), -1).astype(np.float64)
    stats = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([len(x)]),
    }
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return {k: v.tolist() for k, v in stats.items()}


def _image_stats(images: np.ndarray) -> dict[str, Any]:
    """Per-channel statistics of sampled frames in [0, 1], shaped ``(3, 1, 1)`` as LeRobot's."""
    pixels = images.reshape(-1, 3).astype(np.float64) / 255.0
    stats = _stats(pixels)
    stats["count"] = [len(images)]
    return {
        k: v if k == "count" else [[[c]] for c in v]  # (3,) -> (3, 1, 1)
        for k, v in stats.items()
    }


# Import: a LeRobotDataset's episodes as recordings for clfd.video.


def find_episodes(src: pathlib.Path) -> list[Recording]:
    """The episodes of the LeRobotDataset v3.0 at ``src`` as :class:`clfd.recording.Recording`
    (one view per video feature, each a time span of its mp4 file), in episode order.

    Raises:
        DataError: no or a malformed ``meta/info.json``, another format version, no video
            features, unreadable or inconsistent episode metadata (naming the file).
    """
    info = _read_info(src)
    keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    if not keys:
        raise DataError(
            f"{src}: no video features in meta/info.json (image features stored in parquet "
            "are not imported)"
        )
    rows = _read_episodes(src, keys)
    splits = _episode_splits(info, len(rows), src)
    recordings = []
    lengths: dict[pathlib.Path, tuple[float | None, float | None]] = {}
    for row in rows:
        views, spans = [], []
        for key in keys:
            fields = {
                "video_key": key,
                "chunk_index": row[f"videos/{key}/chunk_index"],
                "file_index": row[f"videos/{key}/file_index"],
            }
            relative = inputs.fill_template(info["video_path"], fields, src / "meta/info.json")
            path = inputs.inside(src, relative, src / "meta/info.json")
            if not path.exists():
                raise DataError(f"{path}: missing (episode {row['episode_index']}, {key})")
            views.append(inputs.regular_file(path))
            span = (row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"])
            if path not in lengths:
                lengths[path] = video_duration(path)
            duration, rate = lengths[path]
            # A span past the file's end reads another file's worth of nothing, or overlaps.
            if duration is not None and span[1] > duration + 2 / (rate or 30.0):
                raise DataError(
                    f"{path}: episode {row['episode_index']}'s span ({span[0]:g}, {span[1]:g}) s "
                    f"ends after the video's {duration:g} s"
                )
            spans.append(span)
        name = f"episode_{row['episode_index']:06d}"
        recordings.append(Recording(name, views, splits[row["episode_index"]], spans))
    return recordings


def camera_names(src: pathlib.Path) -> list[str]:
    """The cameras of the import: each video key without ``observation.images.``, made safe
    for a topic name."""
    info = _read_info(src)
    keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    names = [re.sub(r"[^A-Za-z0-9_-]", "_", k.removeprefix(IMAGE_PREFIX)) for k in keys]
    return names if len(set(names)) == len(names) else [f"view{i}" for i in range(len(keys))]


def fps_of(src: pathlib.Path) -> float:
    return float(_read_info(src)["fps"])


def _read_info(src: pathlib.Path) -> dict[str, Any]:
    path = src / "meta" / "info.json"
    if not path.exists():
        raise DataError(f"{src}: not a LeRobotDataset (no meta/info.json)")
    inputs.regular_file(path)
    if path.stat().st_size > _MAX_INFO_BYTES:
        raise DataError(f"{path}: {path.stat().st_size} bytes; a LeRobot info.json is far smaller")
    info = rundir.read_json(path)
    version = info.get("codebase_version")
    if not isinstance(version, str) or not version.startswith("v3."):
        raise DataError(
            f"{path}: codebase_version {version!r}; only LeRobotDataset v3.x is read (convert "
            "v2.1 with lerobot's convert_dataset_v21_to_v30)"
        )
    for field, kind in (("features", dict), ("video_path", str)):
        if not isinstance(info.get(field), kind):
            raise DataError(f"{path}: no valid {field!r}")
    inputs.number(info.get("fps"), "fps", path, low=1e-3, high=10_000)
    for key, feature in info["features"].items():
        if not isinstance(feature, dict):
            raise DataError(f"{path}: feature {str(key)[:80]!r} is not an object")
    if not isinstance(info.get("splits", {}), dict):
        raise DataError(f"{path}: 'splits' is not an object of 'start:end' ranges")
    return info


def _read_episodes(src: pathlib.Path, keys: list[str]) -> list[dict[str, Any]]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((src / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise DataError(f"{src}: no meta/episodes/chunk-*/file-*.parquet")
    wanted = ["episode_index", "length"] + [
        f"videos/{key}/{field}"
        for key in keys
        for field in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
    ]
    rows: list[dict[str, Any]] = []
    for f in files:
        try:
            schema = pq.read_schema(f)
            missing = [c for c in wanted if c not in schema.names]
            if missing:
                raise DataError(f"{f}: no column(s) {', '.join(missing)}")
            rows += pq.read_table(f, columns=wanted).to_pylist()
        except (OSError, pa.ArrowException) as e:
            if isinstance(e, DataError):
                raise
            raise DataError(f"{f}: unreadable parquet ({e})") from None
    where = src / "meta" / "episodes"
    for r in rows:
        inputs.number(r["episode_index"], "episode_index", where, low=0, high=1e7, integer=True)
    rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in rows] != list(range(len(rows))):
        raise DataError(f"{where}: episode indices are not 0..{len(rows) - 1}")
    spans: dict[tuple[str, int, int], list[tuple[float, float, int]]] = {}
    for r in rows:
        episode = f"episode {r['episode_index']}"
        for key in keys:
            for field in ("chunk_index", "file_index"):
                column = f"videos/{key}/{field}"
                what = f"{episode}'s {column}"
                inputs.number(r[column], what, where, low=0, high=1e6, integer=True)
            a, b = (
                inputs.number(
                    r[f"videos/{key}/{end}"],
                    f"{episode}'s {key} {end}",
                    where,
                    low=0,
                    high=_MAX_SECONDS,
                )  # fmt: skip
                for end in ("from_timestamp", "to_timestamp")
            )
            if not a < b:
                raise DataError(f"{where}: {episode} has an empty {key} span ({a}, {b})")
            file = (key, r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"])
            spans.setdefault(file, []).append((a, b, r["episode_index"]))
    for (key, chunk, file), ranges in spans.items():  # episodes share files, never frames
        ranges.sort()
        for (_, end, first), (start, _, second) in zip(ranges, ranges[1:], strict=False):
            if start < end - 1e-6:
                raise DataError(
                    f"{where}: episodes {first} and {second} overlap in {key} chunk {chunk} "
                    f"file {file} ({end:g} s > {start:g} s)"
                )
    return rows


def _episode_splits(info: dict[str, Any], n: int, src: pathlib.Path) -> list[str | None]:
    """Each episode's split from ``info["splits"]`` (``"start:end"`` episode ranges) when it
    names a val or test split; otherwise ``None`` (drawn at import)."""
    splits: list[str | None] = [None] * n
    given = info.get("splits") or {}  # an object: _read_info checked
    named = {_SPLIT_NAMES.get(str(k).lower()): v for k, v in given.items()}
    if not {"val", "test"} & set(named):
        return splits
    for split, span in named.items():
        if split is None:
            continue
        try:
            a, b = (int(x) for x in str(span).split(":"))
        except ValueError:
            raise DataError(f"{src}/meta/info.json: split {split} is {span!r}, not 'a:b'") from None
        for i in range(max(a, 0), min(b, n)):
            splits[i] = split
    if None in splits:
        raise DataError(
            f"{src}/meta/info.json: splits {given} leave episode {splits.index(None)} out"
        )
    return splits


@dataclasses.dataclass
class ExportLerobotArgs:
    """``clfd export-lerobot``'s flags."""

    data: str = dataclasses.field(default="", metadata={"positional": True})
    """demo data set directory"""
    out: str = dataclasses.field(default="", metadata={"required": True})
    """LeRobotDataset directory to write"""
    task: str = DEFAULT_TASK
    """the episodes' task string"""
    crf: int = 18
    """H.264 quality (lower: better)"""

    def validate(self) -> None:
        if not self.out:
            raise InvalidInputError("--out is required")


def run(args: argparse.Namespace) -> int:
    """Writes a data set as a LeRobotDataset (v3.0)."""
    settings = ExportLerobotArgs(**flags.given(args, ExportLerobotArgs))
    settings.validate()
    report = export(settings.data, settings.out, task=settings.task, crf=settings.crf)
    print(
        f"{report['path']}: LeRobotDataset {CODEBASE_VERSION}, {report['episodes']} episodes, "
        f"{report['frames']} frames, cameras {', '.join(report['cameras'])}"
    )
    return 0
