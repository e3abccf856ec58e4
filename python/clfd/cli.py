"""The ``clfd`` command line: one subcommand per pipeline stage, and ``reproduce`` for all."""

from __future__ import annotations

import argparse
import logging
import pathlib
import platform
import sys
from dataclasses import dataclass, field

import numpy as np

import clfd
from clfd import flags, metrics, rundir


def info() -> None:
    """Prints versions and what the native kernels run with."""
    import torch

    print(f"clfd {clfd.__version__} (native {clfd._native.__version__})")
    print(f"python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}")
    print(f"metric kernels: {metrics.instruction_set()}")


def demo(out: str) -> int:
    """The main job on a small default: the quick reproduction (data, training, evaluation,
    report), about 15 minutes on 2 CPU cores; prints the alignment table at the end."""
    from clfd import reproduce

    info()
    print(f"\nrunning the quick reproduction into {out} (resumable; see its report.md)\n")
    return reproduce.main(["--profile", "quick", "--out", out])


_GENERATE = clfd._native.generate_defaults()  # the simulator's defaults, for the help only


@dataclass
class GenDemosArgs:
    """``clfd gen-demos``'s flags (and ``--check``); a flag left unset takes the simulator's
    default (:func:`clfd.data.generate_defaults`), which its help shows."""

    out: str = ""
    """data set directory (required, unless --check DIR)"""
    demos: int | None = field(default=None, metadata={"shown": _GENERATE["demos"]})
    """demos to generate"""
    res: int | None = field(default=None, metadata={"shown": _GENERATE["resolution"]})
    """image side in pixels"""
    cameras: str = "all"
    """all, or a comma-separated list"""
    seed: int | None = field(default=None, metadata={"shown": _GENERATE["seed"]})
    """seed of demo 0"""
    jobs: int | None = field(default=None, metadata={"shown": "0 = one per core"})
    """worker threads"""
    shard: str | None = field(
        default=None, metadata={"shown": "/".join(map(str, _GENERATE["shard"]))}
    )
    """i/n: generate every n-th demo from i"""
    png: bool | None = field(default=None, metadata={"shown": _GENERATE["png"]})
    """store PNG instead of raw RGB"""
    splits: str | None = field(
        default=None, metadata={"shown": "/".join(map(str, _GENERATE["splits"]))}
    )
    """train/val/test proportions"""
    config: str = ""
    """scene config (TOML)"""
    robot_urdf: str = "auto"
    """auto (the config's, CLFD_PANDA_URDF, example-robot-data's Panda, else the bundled one),
    bundled, or a URDF path; recorded in the manifest"""


def gen_demos(args: argparse.Namespace) -> int:
    """Generates (or resumes) a demo data set, or checks one with --check."""
    from clfd import data

    settings = GenDemosArgs(**flags.given(args, GenDemosArgs))
    if args.check is not None:  # `--check DIR` or `--out DIR --check`, as clfd-gen-demos
        target = settings.out if args.check is True else args.check
        if not target:
            raise clfd.InvalidInputError("--check needs a directory (--check DIR)")
        problems = data.verify(target)
        for _, problem in problems:
            print(f"BAD {problem}")  # every problem names its file
        demos = len(list(pathlib.Path(target).glob("demo_?????.mcap")))
        print(f"{target}: {demos} demo files, {len(problems)} problem(s)")
        return 1 if problems else 0
    if not settings.out:
        raise clfd.InvalidInputError("--out is required (or --check DIR)")
    config = settings.config or None
    robot = data.resolve_robot(
        None if settings.robot_urdf == "bundled" else settings.robot_urdf, config
    )
    info_ = clfd._native.robot_info(robot)
    print(f"robot: {info_['name']} ({info_['urdf'] or 'bundled low-poly Panda'})")
    cameras = None if settings.cameras == "all" else settings.cameras.split(",")
    shard = _ints("--shard", settings.shard, 2, "i/n, e.g. 0/2") if settings.shard else None
    splits = (
        _ints("--splits", settings.splits, 3, "train/val/test, e.g. 100/25/25")
        if settings.splits
        else None
    )
    report = data.generate(
        settings.out,
        demos=settings.demos,
        resolution=settings.res,
        cameras=cameras,
        seed=settings.seed,
        jobs=settings.jobs,
        shard=shard,  # type: ignore[arg-type]
        png=settings.png,
        splits=splits,  # type: ignore[arg-type]
        config=config,
        robot_urdf=robot,
    )
    print(
        f"{settings.out}: wrote {report['written']} demos ({report['skipped']} already there), "
        f"{len(report['failed_seeds'])} failed seeds retried, {report['frames']} frames in "
        f"{report['seconds']:.1f} s"
    )
    return 1 if report["given_up"] else 0


def _require(**values: object) -> None:
    missing = [f"--{name}" for name, value in values.items() if not value]
    if missing:
        raise clfd.InvalidInputError(f"{' and '.join(missing)} required")


def _ints(flag: str, text: str, count: int, form: str) -> tuple[int, ...]:
    parts = text.split("/")
    if len(parts) != count or not all(p.strip().isdigit() for p in parts):
        raise clfd.InvalidInputError(f"{flag} must be {form}, got {text!r}")
    return tuple(int(p) for p in parts)


@dataclass
class EmbedArgs:
    """``clfd embed``'s flags."""

    checkpoint: str = field(default="", metadata={"required": True})
    """best.pt or last.pt of a run"""
    data: str = field(default="", metadata={"required": True})
    """data set directory"""
    split: str = field(default="test", metadata={"choices": ("train", "val", "test", "all")})
    """the split to embed"""
    cameras: list[str] | None = None
    """cameras to embed (default: all)"""
    out: str = ""
    """output .npz (default: beside the checkpoint)"""

    def validate(self) -> None:
        flags.check_choices(self)
        _require(checkpoint=self.checkpoint, data=self.data)


def embed(args: argparse.Namespace) -> int:
    """Writes the embeddings of every frame of every camera of a split (.npz)."""
    from clfd.embed import embed_split

    settings = EmbedArgs(**flags.given(args, EmbedArgs))
    settings.validate()
    checkpoint = settings.checkpoint
    out = settings.out or f"{checkpoint.rsplit('.', 1)[0]}-{settings.split}-embeddings.npz"
    split = None if settings.split == "all" else settings.split
    path = embed_split(checkpoint, settings.data, out, split=split, cameras=settings.cameras)
    with np.load(path) as f:
        shape = f["embeddings"].shape
    print(f"{path}: {shape[0]} steps x {shape[1]} cameras x {shape[2]}-d embeddings")
    return 0


@dataclass
class EvaluateArgs:
    """``clfd evaluate``'s flags."""

    checkpoint: list[str] = field(default_factory=list, metadata={"required": True, "nargs": "+"})
    """best.pt of one or more runs"""
    data: str = field(default="", metadata={"required": True})
    """data set directory"""
    suite: bool = False
    """also run the temporal suite"""
    seen: list[str] | None = None
    """seen cameras (default: those each encoder trained on)"""
    seeds: list[str] = field(default_factory=lambda: ["0", "1", "2"])
    """label-draw seeds for the suite (default: 0,1,2)"""
    out: str = ""
    """write the results here (.json)"""

    def validate(self) -> None:
        _require(checkpoint=self.checkpoint, data=self.data)


def evaluate(args: argparse.Namespace) -> int:
    """Test-split alignment error of trained encoders; with --suite also TCC's suite (phase
    classification at 10/50/100 % labels, progression R^2, Kendall's tau, retrieval)."""
    import json
    import pathlib

    from clfd import suite
    from clfd.data import DemoStore, check_generator
    from clfd.embed import Encoder
    from clfd.evaluate import alignment_error, mean_interval

    args = EvaluateArgs(**flags.given(args, EvaluateArgs))  # type: ignore[assignment]
    args.validate()
    store = DemoStore(args.data)
    check_generator(store)
    given = args.seen or None
    try:
        seeds = [int(x) for x in args.seeds]
    except ValueError:
        raise clfd.InvalidInputError(
            f"--seeds must be comma-separated integers, e.g. 0,1,2; got {','.join(args.seeds)!r}"
        ) from None
    runs, errors = [], []
    for checkpoint in args.checkpoint:
        encoder = Encoder.load(checkpoint)
        config = encoder.config
        # Seen means what the encoder was trained on (the first three of the store, the old
        # default, gave wrist, front, top for encoders trained on front, top, overhead).
        seen = given or list(config.cameras)
        missing = sorted(set(seen) - set(store.cameras))
        if missing:
            raise clfd.InvalidInputError(
                f"{args.data} has no camera {', '.join(missing)} (seen cameras of {checkpoint}; "
                "--seen picks others)"
            )
        error = alignment_error(encoder, store, seen)["normalised"]
        errors.append(error)
        print(
            f"{checkpoint}: test alignment error {error:.2f} % ({config.method}/{config.encoder})"
        )
        if args.suite:
            result = suite.run_suite(
                encoder.model, config, store, seen=seen, seeds=seeds, progress=True
            )
            result["checkpoint"] = checkpoint
            result["method"] = config.method
            runs.append(result)
            if not result["phases"]:
                for note in result["skipped"]:
                    print(f"  skipped: {note}")
    summary = {"test_alignment_error": mean_interval(errors)}
    if args.suite:
        label = runs[0]["method"] if len({r["method"] for r in runs}) == 1 else "runs"
        print("\n".join(suite.report_section({label: runs})))
        summary["suite"] = {"runs": runs, "summary": suite.summarise(runs)}
    if args.out:
        path = pathlib.Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = suite.dumps(summary) if args.suite else json.dumps(summary, indent=2)
        rundir.write_text(path, text)
        print(f"wrote {path}")
    return 0


def _help(command: object) -> str:
    """A command's docstring as argparse help, whose ``%`` would start a format (``clfd -h``
    printed a dict for evaluate's "10/50/100 % labels", #31)."""
    return (getattr(command, "__doc__", None) or "").replace("%", "%%")


def _log_to_stderr() -> None:
    """Conditions worth telling (views trimmed on import, TensorBoard off) as one line each,
    ``clfd.video: sequence 3: views have [24, 23] frames; trimmed to 23``, not as warnings with
    a source line."""
    logger = logging.getLogger("clfd")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False


def main(argv: list[str] | None = None) -> int:
    from clfd import lerobot, reproduce, video  # torch loads here, not on `import clfd.cli`

    _log_to_stderr()

    parser = argparse.ArgumentParser(prog="clfd", description=__doc__)
    parser.add_argument("--version", action="version", version=f"clfd {clfd.__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("info", help=_help(info))
    demo_parser = commands.add_parser("demo", help=_help(demo))
    demo_parser.add_argument("--out", default="reports/quick", help="report directory")
    gen = commands.add_parser("gen-demos", help=_help(gen_demos))
    flags.add_arguments(gen, GenDemosArgs)  # unset flags stay None: the simulator's defaults
    gen.add_argument(
        "--check",
        nargs="?",
        const=True,
        default=None,
        metavar="DIR",
        help="verify the data set DIR (or --out), as clfd-gen-demos --check DIR",
    )
    commands.add_parser("train", help="train an encoder (CLfD, TCN, CMC or TCC); see clfd train -h")
    flags.add_arguments(commands.add_parser("embed", help=_help(embed)), EmbedArgs)
    flags.add_arguments(commands.add_parser("evaluate", help=_help(evaluate)), EvaluateArgs)
    rep = commands.add_parser(
        "reproduce", help="the whole chain: data, training, evaluation, report"
    )
    reproduce.add_arguments(rep)
    imp = commands.add_parser("import-videos", help="convert multi-view recordings into a store")
    video.add_arguments(imp)
    lerobot_parser = commands.add_parser(
        "export-lerobot", help="write a data set as a LeRobotDataset (v3.0)"
    )
    lerobot.add_arguments(lerobot_parser)
    commands.add_parser("rl", help="DDPG + HER on embedding rewards; see clfd rl -h")
    tokens = sys.argv[1:] if argv is None else list(argv)
    if tokens and tokens[0] in ("train", "rl"):  # they parse their own flags
        args = argparse.Namespace(command=tokens[0], rest=tokens[1:])
    else:
        args = parser.parse_args(tokens)
    try:
        return _dispatch(args)
    except (ValueError, OSError, FloatingPointError, RuntimeError) as e:
        print(f"clfd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"clfd {args.command}: interrupted; rerun the same command to resume", file=sys.stderr
        )
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    from clfd import lerobot, reproduce, rl, train, video

    if args.command == "import-videos":
        return video.run(args)
    if args.command == "export-lerobot":
        return lerobot.run(args)
    if args.command == "rl":
        return rl.main(args.rest)
    if args.command == "train":
        return train.main(args.rest)
    if args.command == "reproduce":
        return reproduce.run(args)
    if args.command == "gen-demos":
        return gen_demos(args)
    if args.command == "embed":
        return embed(args)
    if args.command == "evaluate":
        return evaluate(args)
    if args.command == "demo":
        return demo(args.out)
    info()
    return 0


if __name__ == "__main__":
    sys.exit(main())
