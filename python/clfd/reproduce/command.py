"""``clfd reproduce``: its flags (:class:`ReproduceArgs`) and the command, which prints the timed
estimate, fits the profile to its budget and runs the chain (:func:`clfd.reproduce.reproduce`)."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from dataclasses import dataclass, field

from clfd import flags, rundir
from clfd.methods import METHODS
from clfd.reproduce.profiles import PROFILES, Profile, estimate_training_seconds, fit_to_budget
from clfd.reproduce.report import claims_table
from clfd.reproduce.stages import reproduce


@dataclass
class ReproduceArgs:
    """``clfd reproduce``'s flags: a profile, and what of it to override (unset: the
    profile's)."""

    profile: str = field(default="quick", metadata={"choices": tuple(PROFILES)})
    """the profile: quick (a smoke test, ~13 min on 2 cores), standard (~3 h), invariant
    (also trains on random cameras, ~1 h estimated), paper (a GPU)"""
    out: str = ""
    """report directory (default: reports/PROFILE)"""
    data: str = ""
    """use this data set instead of generating one (default: generate it into OUT/data)"""
    seeds: list[str] | None = None
    """seeds of every run (default: the profile's)"""
    epochs: int | None = None
    """training epochs (default: the profile's)"""
    methods: list[str] | None = field(default=None, metadata={"choices": METHODS})
    """methods to train (default: the profile's)"""
    seen: list[str] | None = field(default=None, metadata={"shown": ",".join(Profile.seen_cameras)})
    """the cameras encoders train on; the others are unseen"""
    suite: bool | None = None
    """run the temporal evaluation suite on every run (default: the profile's; quick: no)"""
    progress: bool = True
    """progress bars and a line per stage"""
    estimate: bool = True
    """first print the timed estimate of the training time"""

    def validate(self) -> None:
        flags.check_choices(self)

    def profile_to_run(self) -> Profile:
        """The profile with the overrides given."""
        profile = PROFILES[self.profile]
        if self.seeds:
            profile = dataclasses.replace(profile, seeds=tuple(int(s) for s in self.seeds))
        if self.epochs:
            settings = dataclasses.replace(profile.train, epochs=self.epochs)
            profile = dataclasses.replace(profile, train=settings)
        if self.methods:
            profile = dataclasses.replace(profile, methods=tuple(self.methods))
        if self.seen:
            profile = dataclasses.replace(profile, seen_cameras=tuple(self.seen))
        if self.suite is not None:
            profile = dataclasses.replace(profile, suite=self.suite)
        return profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    flags.add_arguments(parser, ReproduceArgs)


def run(args: argparse.Namespace) -> int:
    """The whole chain: data, training, evaluation, report."""
    settings = ReproduceArgs(**flags.given(args, ReproduceArgs))
    settings.validate()
    profile = settings.profile_to_run()
    out = settings.out or f"reports/{profile.name}"
    with rundir.exclusive(out, "clfd reproduce"):
        return _run(settings, profile, out)


def _run(settings: ReproduceArgs, profile: Profile, out: str) -> int:
    started = time.perf_counter()
    if settings.epochs:  # asked for: no budget applies
        profile = dataclasses.replace(profile, training_budget_s=None)
    if settings.estimate or profile.training_budget_s is not None:
        estimate = estimate_training_seconds(profile)
        rates = ", ".join(
            f"{e} {r['train']:.0f} img/s training, {r['inference']:.0f} inference"
            for e, r in estimate["images_per_s"].items()
        )
        print(
            f"estimated training time of the {profile.name} profile on {estimate['device']}"
            f"{' (bf16)' if estimate['bf16'] else ''}: {estimate['seconds'] / 3600:.1f} h "
            f"({rates}; evaluation and RL come on top; runs already done are skipped)",
            file=sys.stderr,
            flush=True,
        )
        profile, note = fit_to_budget(profile, estimate["seconds"], pathlib.Path(out))
        if note:
            print(f"clfd reproduce: {note}", file=sys.stderr, flush=True)
    path = reproduce(profile, out, data_dir=settings.data or None, progress=settings.progress)
    print(f"\n{claims_table(path)}\n")
    print(f"report: {path} ({time.perf_counter() - started:.0f} s)")
    return 0
