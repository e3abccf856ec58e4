"""The ``clfd`` command line: one subcommand per pipeline stage, and ``reproduce`` for all.

Every subcommand is one entry of :func:`_commands`: its handler ``run(args)``, what adds its
flags (one Args dataclass through :mod:`clfd.flags`: a flag per field, its help the field's
docstring) and its help line. The handler reads its settings back with ``flags.given`` into the
same dataclass, whose ``validate()`` checks them; errors become one
``clfd <command>: error: ...`` line (:func:`main`)."""

from __future__ import annotations

import argparse
import logging
import pathlib
import platform
import sys
from collections.abc import Callable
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


@dataclass
class InfoArgs:
    """``clfd info`` takes no flags."""


def info_command(args: argparse.Namespace) -> int:
    """Prints versions and what the native kernels run with."""
    info()
    return 0


@dataclass
class DemoArgs:
    """``clfd demo``'s flags."""

    out: str = "reports/quick"
    """report directory"""


def demo(args: argparse.Namespace) -> int:
    """The main job on a small default: the quick reproduction (data, training, evaluation,
    report), about 15 minutes on 2 CPU cores; prints the claims table at the end."""
    out = DemoArgs(**flags.given(args, DemoArgs)).out
    info()
    print(f"\nrunning the quick reproduction into {out} (resumable; see its report.md)\n")
    return main(["reproduce", "--profile", "quick", "--out", out])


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
    random_cameras: int | None = field(default=None, metadata={"shown": "the config's, 0"})
    """K more cameras, random0..random{K-1}, at viewpoints drawn per demo (the config's
    [random_cameras] sets their distribution; docs/data.md)"""
    check: str | None = field(
        default=None, metadata={"nargs": "?", "const": "", "metavar": "DIR", "shown": "off"}
    )
    """verify the data set DIR (or --out) instead of generating, as clfd-gen-demos --check DIR"""


def gen_demos(args: argparse.Namespace) -> int:
    """Generates (or resumes) a demo data set, or checks one with --check."""
    from clfd import data

    settings = GenDemosArgs(**flags.given(args, GenDemosArgs))
    if settings.check is not None:  # `--check DIR` or `--out DIR --check`, as clfd-gen-demos
        target = settings.check or settings.out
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
        random_cameras=settings.random_cameras,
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


def _commands() -> dict[str, tuple[Callable[[argparse.Namespace], int], Callable, str]]:
    """Every subcommand: its handler, what adds its flags (one Args dataclass through
    :mod:`clfd.flags` each) and its one-line help."""
    from clfd import lerobot, reproduce, rl, train, video  # torch loads here, not on import

    def dataclass_flags(cls: type) -> Callable[[argparse.ArgumentParser], None]:
        return lambda parser: flags.add_arguments(parser, cls)

    return {
        "info": (info_command, dataclass_flags(InfoArgs), _help(info)),
        "demo": (demo, dataclass_flags(DemoArgs), _help(demo)),
        "gen-demos": (gen_demos, dataclass_flags(GenDemosArgs), _help(gen_demos)),
        "train": (train.run, train.add_arguments, _help(train.run)),
        "embed": (embed, dataclass_flags(EmbedArgs), _help(embed)),
        "evaluate": (evaluate, dataclass_flags(EvaluateArgs), _help(evaluate)),
        "reproduce": (reproduce.run, reproduce.add_arguments, _help(reproduce.run)),
        "import-videos": (video.run, dataclass_flags(video.ImportVideosArgs), _help(video.run)),
        "export-lerobot": (
            lerobot.run,
            dataclass_flags(lerobot.ExportLerobotArgs),
            _help(lerobot.run),
        ),
        "rl": (rl.run, rl.add_arguments, _help(rl.run)),
    }


def _first_line(text: str) -> str:
    return text.split("\n\n")[0].strip()


def parser() -> argparse.ArgumentParser:
    """The ``clfd`` parser, one subparser per command."""
    top = argparse.ArgumentParser(prog="clfd", description=__doc__)
    top.add_argument("--version", action="version", version=f"clfd {clfd.__version__}")
    subparsers = top.add_subparsers(dest="command", required=True)
    for name, (_, add_flags, text) in _commands().items():
        add_flags(subparsers.add_parser(name, help=_first_line(text), description=text))
    return top


def command_parser(name: str) -> argparse.ArgumentParser:
    """The parser of one subcommand (``clfd NAME``)."""
    subparsers = next(a for a in parser()._actions if isinstance(a, argparse._SubParsersAction))
    return subparsers.choices[name]


def main(argv: list[str] | None = None) -> int:
    _log_to_stderr()
    commands = _commands()
    args = parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        return commands[args.command][0](args)
    except (ValueError, OSError, FloatingPointError, RuntimeError) as e:
        print(f"clfd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"clfd {args.command}: interrupted; rerun the same command to resume", file=sys.stderr
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
