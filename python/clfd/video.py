"""Import synchronized multi-view recordings into the demo store: ``clfd import-videos``.

    clfd import-videos ~/multiview-pouring --out data/pouring --layout pouring --res 128
    clfd import-videos recordings/ --out data/mine --layout frames --fps 15
    clfd import-videos recordings/ --out data/mine --layout videos --splits 8/1/1

Layouts (``SRC`` is the folder given):

- ``pouring``: the Multi-View Pouring release as its users have it: ``SRC/videos/<split>/``
  (``train``, ``val`` or ``valid`` or ``validation``, ``test``) holding ``<sequence>_view<i>``
  video files (``.mov``, ``.mp4``, ``.avi``), one per view. Splits come from the folders.
- ``frames``: ``SRC/<sequence>/<view>/`` folders of numbered images (``.png``, ``.jpg``).
- ``videos``: ``SRC/<sequence>/`` folders of one video per view (views sorted by file name).
- ``lerobot``: a LeRobotDataset v3.0 folder (``meta/info.json``, ``meta/episodes/``,
  ``videos/``; see ``clfd.lerobot``): episodes become sequences, video features views named
  after their keys, at the data set's fps; splits from ``info.json`` when it names val or test.

For ``frames`` and ``videos`` the splits are drawn by ``--seed`` in the proportions of
``--splits``. Views of one sequence that differ in length are trimmed to the shortest with a
warning, or refused when they differ by more than ``--tolerance`` (a fraction of the longest).
Frames are resized (area-averaged) to ``--res`` x ``--res`` after a centre crop to a square;
``--fps`` resamples videos in time (default: every frame). The imported demos have images only:
training and alignment evaluation run on them unchanged; stage classification and RL refuse.
Cameras are named ``view0``, ``view1``, ... (``lerobot``: after the video keys).
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clfd import DataError, InvalidInputError, _native, flags, rundir
from clfd.recording import VIDEO_SUFFIXES, Recording, read_view, video_fps

__all__ = ["LAYOUTS", "ImportVideosArgs", "find_sequences", "import_videos", "run"]

log = logging.getLogger(__name__)

LAYOUTS = ("pouring", "frames", "videos", "lerobot")
# The generator's: imported and generated data sets are the same size unless asked otherwise.
DEFAULT_RESOLUTION: int = _native.generate_defaults()["resolution"]
_POURING_SPLITS = {
    "train": "train",
    "val": "val",
    "valid": "val",
    "validation": "val",
    "test": "test",
}
_VIEW_NAME = re.compile(r"^(?P<sequence>.+)_view(?P<view>\d+)$")


def find_sequences(src: pathlib.Path, layout: str) -> list[Recording]:
    """The sequences of ``src`` in ``layout``, sorted by name.

    Raises:
        DataError: no sequences, or sequences with different numbers of views.
    """
    if not src.is_dir():
        raise DataError(f"{src}: not a directory")
    sequences: list[Recording] = []
    if layout == "pouring":
        root = src / "videos" if (src / "videos").is_dir() else src
        for split_dir in sorted(p for p in root.iterdir() if p.is_dir()):
            split = _POURING_SPLITS.get(split_dir.name.lower())
            if split is None:
                continue
            groups: dict[str, dict[int, pathlib.Path]] = {}
            for f in sorted(split_dir.iterdir()):
                match = _VIEW_NAME.match(f.stem)
                if f.suffix.lower() in VIDEO_SUFFIXES and match:
                    groups.setdefault(match["sequence"], {})[int(match["view"])] = f
            for name, views in sorted(groups.items()):
                sequences.append(Recording(name, [views[k] for k in sorted(views)], split))
    elif layout == "frames":
        for seq in sorted(p for p in src.iterdir() if p.is_dir()):
            views = sorted(p for p in seq.iterdir() if p.is_dir())
            if views:
                sequences.append(Recording(seq.name, views))
    elif layout == "videos":
        for seq in sorted(p for p in src.iterdir() if p.is_dir()):
            views = sorted(f for f in seq.iterdir() if f.suffix.lower() in VIDEO_SUFFIXES)
            if views:
                sequences.append(Recording(seq.name, views))
    elif layout == "lerobot":
        from clfd import lerobot

        sequences = lerobot.find_episodes(src)
    else:
        raise InvalidInputError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if not sequences:
        hint = {
            "pouring": "videos/<train|val|test>/<sequence>_view<i>.mov files",
            "frames": "<sequence>/<view>/ folders of numbered images",
            "videos": "<sequence>/ folders of video files",
            "lerobot": "episodes in meta/episodes/",
        }[layout]
        raise DataError(f"{src}: no sequences found for layout {layout!r} (expected {hint})")
    counts = {len(s.views) for s in sequences}
    if len(counts) > 1:
        by_count = {n: [s.name for s in sequences if len(s.views) == n][:3] for n in counts}
        raise DataError(f"{src}: sequences have different numbers of views: {by_count}")
    if counts == {1}:
        raise DataError(f"{src}: every sequence has one view; alignment needs at least two")
    return sequences


def _assign_splits(sequences: list[Recording], ratios: Sequence[int], seed: int) -> None:
    if all(s.split for s in sequences):
        return
    total = sum(ratios)
    n = len(sequences)
    n_train = round(n * ratios[0] / total)
    n_val = round(n * (ratios[0] + ratios[1]) / total) - n_train
    order = np.random.default_rng(seed).permutation(n)
    for rank, i in enumerate(order):
        sequences[i].split = (
            "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
        )


def import_videos(
    src: str | pathlib.Path,
    out: str | pathlib.Path,
    *,
    layout: str = "videos",
    resolution: int = DEFAULT_RESOLUTION,
    fps: float | None = None,
    splits: Sequence[int] = (8, 1, 1),
    seed: int = 0,
    tolerance: float = 0.05,
    png: bool = False,
    progress: bool = True,
) -> dict[str, object]:
    """Converts the sequences of ``src`` into a demo store at ``out``; resumable (complete
    demos are kept). Returns ``{"demos", "frames", "trimmed", "skipped"}``.

    Raises:
        DataError: unreadable videos or images, no sequences, mismatched view counts, views
            whose lengths differ by more than ``tolerance`` (all naming the file or sequence).
    """
    src, out = pathlib.Path(src), pathlib.Path(out)
    if not 1 <= resolution <= 4096:
        raise InvalidInputError(f"resolution must be in 1..4096, got {resolution}")
    sequences = find_sequences(src, layout)
    _assign_splits(sequences, splits, seed)
    order = {"train": 0, "val": 1, "test": 2}
    sequences.sort(key=lambda s: (order[s.split or "train"], s.name))  # manifest order
    counts = [sum(s.split == k for s in sequences) for k in order]
    n_views = len(sequences[0].views)
    cameras = [f"view{i}" for i in range(n_views)]
    rate = fps or video_fps(sequences[0].views[0]) or 30.0
    if layout == "lerobot":
        from clfd import lerobot

        cameras, rate = lerobot.camera_names(src), fps or lerobot.fps_of(src)
    settings = {
        "src": str(src.resolve()),
        "layout": layout,
        "resolution": resolution,
        "fps": rate,
        "seed": seed,
        "splits": list(splits),
        "tolerance": tolerance,
        "png": png,
        "sequences": [[s.name, s.split or "train"] for s in sequences],
    }
    with rundir.exclusive(out, "clfd import-videos"):
        _check_resumable_import(out, settings)
        return _write_store(out, sequences, cameras, counts, settings, fps, progress)


def _write_store(
    out: pathlib.Path,
    sequences: list[Recording],
    cameras: list[str],
    counts: list[int],
    settings: dict[str, Any],
    fps: float | None,
    progress: bool,
) -> dict[str, object]:
    """Writes every sequence not yet in ``out`` (the import's ``settings``; ``fps``: the rate
    asked for, None to keep the videos')."""
    from tqdm import tqdm

    resolution, tolerance = settings["resolution"], settings["tolerance"]
    n_views = len(cameras)
    _native.create_image_dataset(
        str(out),
        cameras=cameras,
        width=resolution,
        height=resolution,
        demos=len(sequences),
        splits=tuple(counts),
        fps=float(settings["fps"]),
        source=f"import:{settings['layout']}:{pathlib.Path(settings['src']).name}",
        png=settings["png"],
    )
    frames_written, trimmed, skipped = 0, [], 0
    for index, seq in enumerate(tqdm(sequences, desc="import", disable=not progress)):
        if (out / f"demo_{index:05d}.mcap").exists():
            skipped += 1
            continue
        spans = seq.spans or [None] * len(seq.views)
        views = [
            iter(read_view(v, resolution, fps, span))
            for v, span in zip(seq.views, spans, strict=True)
        ]
        # Streamed: one frame per view is in memory at a time, however long the recording.
        writer = _native.ImageDemoWriter(str(out), index)
        lengths = [0] * n_views
        while True:
            step = [next(view, None) for view in views]
            for i, frame in enumerate(step):
                lengths[i] += frame is not None
            if any(frame is None for frame in step):
                break
            writer.write_step(np.ascontiguousarray(np.stack(step)))
        for i, view in enumerate(views):  # what the longer views hold past the shortest
            lengths[i] += sum(1 for _ in view)
        if min(lengths) == 0:
            del writer  # unfinished: its partial file goes
            raise DataError(f"{seq.views[lengths.index(0)]}: no frames")
        if max(lengths) - min(lengths) > tolerance * max(lengths):
            del writer
            raise DataError(
                f"sequence {seq.name}: its views have {lengths} frames, more than "
                f"{tolerance:.0%} apart (raise --tolerance to trim them to the shortest)"
            )
        if len(set(lengths)) > 1:
            log.warning(
                "sequence %s: views have %s frames; trimmed to %d", seq.name, lengths, min(lengths)
            )
            trimmed.append(seq.name)
        writer.finish(seq.split or "train")
        frames_written += min(lengths) * n_views
    return {
        "demos": len(sequences),
        "frames": frames_written,
        "trimmed": trimmed,
        "skipped": skipped,
    }


IMPORT_SETTINGS = "import-settings.json"


def _check_resumable_import(out: pathlib.Path, settings: dict[str, object]) -> None:
    """Records the import's settings (and which sequence went to which split) on the first
    run, and refuses a resume with other ones: a resume with another ``--seed`` used to put a
    sequence in two splits and lose others."""
    path = out / IMPORT_SETTINGS
    if path.exists():
        try:
            saved = rundir.read_json(path)
        except DataError as e:
            raise DataError(f"{e}: delete {out} to import again") from None
        saved = {k: v for k, v in saved.items() if k in settings}
        rundir.refuse_other_settings(
            out, "an import", saved, settings, shown={"sequences": "the sequences or their splits"}
        )
        return
    if out.exists() and any(out.glob("demo_*.mcap")):
        return  # an import from before settings were recorded: nothing to compare against
    out.mkdir(parents=True, exist_ok=True)
    rundir.write_json(path, settings)


@dataclass
class ImportVideosArgs:
    """``clfd import-videos``'s flags."""

    src: str = field(default="", metadata={"positional": True})
    """folder of recordings"""
    out: str = field(default="", metadata={"required": True})
    """data set directory to write"""
    layout: str = field(default="videos", metadata={"choices": LAYOUTS})
    """pouring (videos/<split>/<seq>_view<i>.mov), frames (<seq>/<view>/ images), videos
    (<seq>/ one video per view), lerobot (a LeRobotDataset v3.0)"""
    res: int = DEFAULT_RESOLUTION
    """image side in pixels"""
    fps: float | None = field(default=None, metadata={"shown": "every frame"})
    """resample videos to this rate"""
    splits: str = "8/1/1"
    """train/val/test proportions (frames and videos layouts)"""
    seed: int = 0
    """seed of the split draw"""
    tolerance: float = 0.05
    """largest length difference between views, as a fraction"""
    png: bool = False
    """store PNG instead of raw RGB"""

    def validate(self) -> None:
        flags.check_choices(self)
        if not self.out:
            raise InvalidInputError("--out is required")
        parts = self.splits.split("/")
        if len(parts) != 3 or not all(p.strip().isdigit() for p in parts):
            raise InvalidInputError(
                f"--splits must be train/val/test, e.g. 8/1/1, got {self.splits!r}"
            )


def run(args: argparse.Namespace) -> int:
    """Converts multi-view recordings into a demo store."""
    settings = ImportVideosArgs(**flags.given(args, ImportVideosArgs))
    settings.validate()
    report = import_videos(
        settings.src,
        settings.out,
        layout=settings.layout,
        resolution=settings.res,
        fps=settings.fps,
        splits=[int(x) for x in settings.splits.split("/")],
        seed=settings.seed,
        tolerance=settings.tolerance,
        png=settings.png,
    )
    print(
        f"{settings.out}: {report['demos']} demos ({report['skipped']} already there), "
        f"{report['frames']} frames; trimmed: {', '.join(report['trimmed']) or 'none'}"
    )
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="clfd import-videos", description=run.__doc__)
    flags.add_arguments(parser, ImportVideosArgs)
    sys.exit(run(parser.parse_args()))
