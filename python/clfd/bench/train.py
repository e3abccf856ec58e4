"""Training speed: images/s per method and encoder, fp32 against bf16, and time to a target
alignment error for CLfD against TCN.

    python -m clfd.bench.train                      # both parts, about 10 minutes on 2 cores
    python -m clfd.bench.train --part speed --sizes 64,128,224 --bf16-methods clfd,tcn,cmc
    python -m clfd.bench.train --part convergence --target 20 --epochs 12

Part 1 times whole training steps (forward, loss, backward, Adam) on batches from the store,
and the store read + preprocessing of the same batches, in this process. Part 2 trains CLfD
and TCN with the same encoder, data, batch size and learning rate and reports the wall time
each needs to first reach ``--target`` percent validation alignment error.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np
import torch

from clfd import data
from clfd.datasets import EpochPlan, FrameIndex, Preprocess, ViewPairs
from clfd.encoders import ProjectionHead, build_encoder
from clfd.losses import CMCLoss
from clfd.train import Trainable, TrainConfig, _cpu_has_fast_bf16, _loss, train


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
    bf16: bool,
    batch: int,
    steps: int,
) -> tuple[float, float]:
    """(training images/s, data images/s) for ``steps`` timed steps after one warm-up step."""
    torch.manual_seed(0)
    head = ProjectionHead() if method == "clfd" else None
    model = Trainable(build_encoder(encoder_name), head)
    if bf16:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)
    frames = FrameIndex(store, "train")
    cmc = CMCLoss(len(store.cameras), len(frames), 32, seed=0)
    plan = EpochPlan.draw(frames, store.cameras, seed=0, epoch=1)
    pairs = ViewPairs(store, plan, Preprocess(size), with_negative=method == "tcn")
    config = TrainConfig(data="-", method=method)
    views = 3 if method == "tcn" else 2

    data_start = time.perf_counter()
    loaded = [pairs.__getitems__(range(i * batch, (i + 1) * batch)) for i in range(steps + 1)]
    data_rate = (steps + 1) * batch * views / (time.perf_counter() - data_start)
    for i, b in enumerate(loaded):
        if i == 1:
            start = time.perf_counter()
        x = torch.cat([b[v] for v in ("anchor", "positive", "negative")[:views]])
        if bf16:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            h, z = model(x)
        loss = _loss(config, cmc, h.float(), None if z is None else z.float(), batch, b)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return steps * batch * views / (time.perf_counter() - start), data_rate


def speed(args: argparse.Namespace, store: data.DemoStore) -> None:
    sizes = [int(s) for s in args.sizes.split(",")]
    bf16_methods = set(args.bf16_methods.split(",")) if args.bf16_methods else set()
    print(
        f"\n## Training images/s (batch {args.batch} pairs, {args.steps} timed steps, "
        f"{torch.get_num_threads()} threads; CPU has fast bf16: {_cpu_has_fast_bf16()})\n"
    )
    print("| method | encoder | px | fp32 img/s | bf16 img/s | bf16 / fp32 | data img/s |")
    print("|---|---|---|---|---|---|---|")
    for encoder in ("resnet18", "tcn"):
        for size in sizes:
            for method in ("clfd", "tcn", "cmc"):
                fp32, data_rate = training_rate(
                    store, method, encoder, size, False, args.batch, args.steps
                )
                if method in bf16_methods:
                    bf16, _ = training_rate(store, method, encoder, size, True, args.batch, 1)
                    cells = f"{bf16:.1f} | {bf16 / fp32:.2f}x"
                else:
                    cells = "- | -"
                print(
                    f"| {method} | {encoder} | {size} | {fp32:.1f} | {cells} | {data_rate:.0f} |",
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
    parser.add_argument("--batch", type=int, default=8, help="pairs per speed-test step")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--bf16-methods", default="clfd", help="methods also timed in bf16")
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
