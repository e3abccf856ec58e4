"""Environment steps per second: with rendering and encoding, single and vectorised, against
stepping the physics alone, all in this process.

    python -m clfd.bench.env [--data DIR] [--encoder CHECKPOINT] [--envs 4] [--seconds 5]

Without ``--data`` a small data set is generated into ``data/bench-env``; without
``--encoder`` a ResNet18 is trained for one short epoch on it (the speed does not depend on
how well it is trained).
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np
import torch

from clfd import _native, data
from clfd.env import PandaPickPlaceEnv, make_vector_env
from clfd.train import TrainConfig, train


def _rate(step, seconds: float, per_call: int = 1) -> float:
    step()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        count += per_call
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/bench-env")
    parser.add_argument("--encoder", default=None)
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--camera", default="front")
    args = parser.parse_args()
    path = pathlib.Path(args.data)
    if not (path / "manifest.json").exists():
        data.generate(path, demos=6, resolution=64, splits=(4, 1, 1))
    encoder = args.encoder
    if encoder is None:
        run = train(
            TrainConfig(
                data=str(path),
                out=str(path / "bench-encoder"),
                epochs=1,
                batch_size=16,
                frame_stride=10,
                progress=False,
            )
        )
        encoder = str(run.run_dir / "best.pt")
    store = data.DemoStore(str(path))
    urdf = data.panda_urdf()
    rng = np.random.default_rng(0)

    def actions(n: int) -> np.ndarray:
        return rng.uniform(-1, 1, size=(n, 8)).astype(np.float32)

    sim = _native.Sim(robot_urdf=urdf, seed=0)
    zero = np.zeros(8, np.float32)
    physics = _rate(lambda: sim.step(zero), args.seconds)
    oracle = PandaPickPlaceEnv(path, goal="box", max_steps=10**9)
    oracle.reset(seed=0)
    oracle_rate = _rate(lambda: oracle.step(actions(1)[0]), args.seconds)
    single = PandaPickPlaceEnv(path, encoder=encoder, camera=args.camera, max_steps=10**9)
    single.reset(seed=0)
    single_rate = _rate(lambda: single.step(actions(1)[0]), args.seconds)
    vec = make_vector_env(path, args.envs, encoder=encoder, camera=args.camera, max_steps=10**9)
    vec.reset(seed=0)
    vec_rate = _rate(lambda: vec.step(actions(args.envs)), args.seconds, per_call=args.envs)

    print(
        f"\n## Environment steps/s ({store.width} px {args.camera} camera, "
        f"{torch.get_num_threads()} torch threads)\n"
    )
    print("| what | steps/s | vs physics only |")
    print("|---|---|---|")
    print(f"| physics only (`Sim.step`) | {physics:.0f} | 1.00x |")
    print(f"| env, oracle goal (no rendering) | {oracle_rate:.0f} | {oracle_rate / physics:.2f}x |")
    print(f"| env, render + encode, single | {single_rate:.1f} | {single_rate / physics:.2f}x |")
    print(
        f"| env, render + encode, {args.envs} vectorised | {vec_rate:.1f} | "
        f"{vec_rate / physics:.2f}x (vs single {vec_rate / single_rate:.2f}x) |"
    )


if __name__ == "__main__":
    main()
