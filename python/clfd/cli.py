"""The ``clfd`` command line: one subcommand per pipeline stage that exists so far."""

from __future__ import annotations

import argparse
import platform
import sys

import numpy as np

import clfd
from clfd import metrics

# Stages of the pipeline (DESIGN.md) that this build does not have yet.
NOT_BUILT_YET = [
    "clfd-sim in Python: the world is in Rust (cargo bench -p clfd-sim) but not yet in _native",
    "clfd-sim: headless wgpu rendering of the five cameras",
    "clfd-data: the MCAP demonstration store and clfd-gen-demos",
    "training (CLfD, TCN, CMC), evaluation, the reproduction report, RL",
]


def info() -> None:
    """Prints versions and what the native kernels run with."""
    import torch

    print(f"clfd {clfd.__version__} (native {clfd._native.__version__})")
    print(f"python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}")
    print(f"metric kernels: {metrics.instruction_set()}")


def demo() -> None:
    """Runs what exists of the pipeline on a small default and says what is not built yet."""
    info()
    print("\nalignment error of synthetic two-view demos (embeddings = trajectory + view noise):")
    rng = np.random.default_rng(0)
    for noise in (0.0, 0.1, 0.5, 2.0):
        demos = []
        for _ in range(8):
            t = np.linspace(0, 1, 120, dtype=np.float32)[:, None]
            path = np.concatenate([np.sin(6 * t + k) for k in range(32)], axis=1)
            views = [path + noise * rng.standard_normal(path.shape, np.float32) for _ in range(3)]
            demos.append(views)
        print(f"  view noise {noise:>4}: {metrics.alignment_error_set(demos):6.2f} %")
    print("\nnot built yet:")
    for stage in NOT_BUILT_YET:
        print(f"  - {stage}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="clfd", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("info", help=info.__doc__)
    commands.add_parser("demo", help=demo.__doc__)
    args = parser.parse_args(argv)
    {"info": info, "demo": demo}[args.command]()


if __name__ == "__main__":
    sys.exit(main())
