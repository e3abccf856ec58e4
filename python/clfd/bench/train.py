"""Training speed: images/s per method and encoder, fp32 against bf16, and time to a target
alignment error for CLfD against TCN.

    python -m clfd.bench.train                      # both parts, about 10 minutes on 2 cores
    python -m clfd.bench.train --part speed --sizes 64,96 --methods clfd,tcn
    python -m clfd.bench.train --part convergence --target 20 --epochs 12

Part 1 times whole training steps (forward, loss, backward, Adam) on batches from the store,
and the store read + preprocessing of the same batches, in this process: the baseline (eager
fp32, default Adam, batch 8 pairs) beside the path ``clfd train`` takes, at batch 8 and at the
larger ``--batch``, with the share of the CPU's FP32 peak each reaches. Part 2 trains CLfD
and TCN with the same encoder, data, batch size and learning rate and reports the wall time
each needs to first reach ``--target`` percent validation alignment error.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from clfd import data, metrics
from clfd.bench.metrics import LANES, cpu_clock_ghz
from clfd.config import TrainConfig
from clfd.embed import cpu_has_fast_bf16
from clfd.encoders import build_encoder
from clfd.methods import METHODS, PairMethod
from clfd.sampling import FrameIndex, Preprocess
from clfd.train import Trainable, prepare_for_training, train


def _dataset(path: pathlib.Path, demos: int, resolution: int) -> data.DemoStore:
    if not (path / "manifest.json").exists():
        n_val = max(1, demos // 5)
        data.generate(
            path,
            demos=demos,
            resolution=resolution,
            splits=(demos - 2 * n_val, n_val, n_val),
            progress=True,
        )
    return data.DemoStore(str(path))


def training_rate(
    store: data.DemoStore,
    method: str,
    encoder_name: str,
    size: int,
    trainer_path: bool,
    batch: int,
    steps: int,
) -> tuple[float, float, float]:
    """(training images/s, data images/s, training GFLOP per image) for ``steps`` timed steps
    after one warm-up step. ``trainer_path``: what ``clfd train`` does (bf16 autocast where
    the CPU has fast bf16, channels_last with it, fused Adam); otherwise the baseline, eager
    fp32 with the default Adam."""
    torch.manual_seed(0)
    config = TrainConfig(data="-", method=method)
    frames = FrameIndex(store, "train")
    encoder = build_encoder(encoder_name)
    objective = METHODS[method](config, store.cameras, frames)
    assert isinstance(objective, PairMethod), "the speed table times the pair methods"
    model = Trainable(encoder, objective.head)
    cpu = torch.device("cpu")
    bf16 = trainer_path and cpu_has_fast_bf16()
    if trainer_path:
        optimizer, channels_last = prepare_for_training(model, cpu, bf16, lr=3e-4)
    else:
        optimizer, channels_last = torch.optim.Adam(model.parameters(), lr=3e-4), False
    pairs, _ = objective.epoch_batches(store, Preprocess(size), epoch=1, rank=0, world=1)
    views = objective.views

    data_start = time.perf_counter()
    loaded = [pairs.__getitems__(range(i * batch, (i + 1) * batch)) for i in range(steps + 1)]
    data_rate = (steps + 1) * batch * views / (time.perf_counter() - data_start)

    def step(b: dict[str, torch.Tensor]) -> None:
        x, n = objective.images(b)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            h, z = model(x)
        loss = objective.loss(h.float(), None if z is None else z.float(), n, b)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    with FlopCounterMode(display=False) as flops:
        step(loaded[0])  # the warm-up step, counted
    start = time.perf_counter()
    for b in loaded[1:]:
        step(b)
    rate = steps * batch * views / (time.perf_counter() - start)
    return rate, data_rate, flops.get_total_flops() / (batch * views) / 1e9


def speed(args: argparse.Namespace, store: data.DemoStore) -> None:
    sizes = [int(s) for s in args.sizes.split(",")]
    methods = args.methods.split(",")
    ghz, model = cpu_clock_ghz()
    cores = len(os.sched_getaffinity(0))
    lanes = LANES[metrics.instruction_sets()[0]]
    peak = cores * lanes * 2 * 2 * ghz
    print(
        f"\n## Training images/s ({model}, {torch.get_num_threads()} threads, fast bf16: "
        f"{cpu_has_fast_bf16()}; {args.steps} timed steps; FP32 peak estimate {peak:.0f} "
        f"GFLOP/s = {cores} cores x {lanes} lanes x 2 FMA x 2 units x {ghz:.2f} GHz)\n"
    )
    print(
        "Baseline: eager fp32, default Adam, batch 8 pairs. `clfd train`: its own path "
        "(bf16 autocast where fast, channels_last, fused Adam), at batch 8 pairs and at "
        f"{args.batch} pairs (the standard profile's). % peak: counted training FLOPs x "
        "images/s against the FP32 peak.\n"
    )
    print(
        f"| method | encoder | px | baseline img/s | clfd train, 8 pairs | clfd train, "
        f"{args.batch} pairs | % FP32 peak (baseline -> best) | data img/s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for encoder in ("resnet18", "tcn"):
        for size in sizes:
            for method in methods:
                base, data_rate, gflop = training_rate(
                    store, method, encoder, size, False, 8, args.steps
                )
                small, _, _ = training_rate(store, method, encoder, size, True, 8, args.steps)
                big, _, _ = training_rate(
                    store, method, encoder, size, True, args.batch, args.steps
                )
                best = max(small, big)
                print(
                    f"| {method} | {encoder} | {size} | {base:.1f} | {small:.1f} "
                    f"({small / base:.2f}x) | {big:.1f} ({big / base:.2f}x) | "
                    f"{100 * base * gflop / peak:.0f} % -> {100 * best * gflop / peak:.0f} % "
                    f"| {data_rate:.0f} |",
                    flush=True,
                )


def convergence(args: argparse.Namespace, store: data.DemoStore, path: pathlib.Path) -> None:
    print(
        f"\n## Wall time to {args.target} % validation alignment error ({args.encoder}, "
        f"{args.epochs} epochs max, batch {args.batch_size}, lr {args.lr})\n"
    )
    reached = {}
    for method in ("clfd", "tcn"):
        result = train(
            TrainConfig(
                data=str(path),
                out=str(path.parent / f"bench-runs/{method}-{args.encoder}"),
                method=method,
                encoder=args.encoder,
                epochs=args.epochs,
                lr=args.lr,
                batch_size=args.batch_size,
                frame_stride=args.frame_stride,
                progress=False,
                cameras=args.cameras.split(","),
            )
        )
        hit = [r for r in result.history if r["val_alignment_error"] <= args.target]
        curve = ", ".join(f"{r['val_alignment_error']:.1f}" for r in result.history)
        reached[method] = (hit[0]["epoch"], hit[0]["wall_s"]) if hit else None
        where = f"epoch {hit[0]['epoch']}, {hit[0]['wall_s']:.0f} s" if hit else "not reached"
        print(
            f"- {method}: {where}; best {result.best_alignment_error:.1f} %; per epoch: {curve}",
            flush=True,
        )
    if reached["clfd"] and reached["tcn"]:
        print(
            f"\nTCN / CLfD wall time to {args.target} %: "
            f"{reached['tcn'][1] / reached['clfd'][1]:.2f}x"
        )
    else:
        print(f"\nnot both reached {args.target} %: see the curves above")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=["speed", "convergence", "both"], default="both")
    parser.add_argument("--data", default="data/bench-train", help="generated when absent")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--res", type=int, default=64, help="resolution of generated demos")
    parser.add_argument("--sizes", default="64,128,224")
    parser.add_argument("--batch", type=int, default=32, help="pairs per step, large batch")
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--methods", default="clfd,tcn,cmc", help="methods to time")
    parser.add_argument("--encoder", default="resnet18")
    parser.add_argument("--target", type=float, default=20.0)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--frame-stride", type=int, default=3)
    parser.add_argument("--cameras", default="front,top,overhead")
    args = parser.parse_args()
    path = pathlib.Path(args.data)
    store = _dataset(path, args.demos, args.res)
    np.set_printoptions(precision=2)
    if args.part in ("speed", "both"):
        speed(args, store)
    if args.part in ("convergence", "both"):
        convergence(args, store, path)


if __name__ == "__main__":
    main()
