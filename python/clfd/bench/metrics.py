"""Benchmark of the metric kernels, every path this CPU has, against numpy and torch on the CPU.

    python -m clfd.bench.metrics [--lengths 100 1000 10000] [--dim 32] [--ops nearest cosine]

For each length L it times, in one process, one nearest-neighbour search of an L x D view in
another (the work inside one alignment-error pair) and one L x L cosine-similarity matrix:
ours on every kernel path the CPU supports (``avx512``, ``avx2``, ``baseline``; the one
``CLFD_ISA`` would force), numpy (nearest: broadcast squared distances + argmin in row blocks
so memory stays bounded; cosine: normalise + matmul) and torch (``torch.cdist`` + argmin;
``F.normalize`` + matmul), in interleaved rounds (best of each). It checks that they agree
and prints the ratios. GFLOP/s counts
2 * L * L * D flops (the dot products) per call; the peak is cores x f32 lanes of the widest
path x 2 (FMA) x 2 FMA units x clock from /proc/cpuinfo, and ``% path`` is against the peak of
that path's own vector width. The cosine matrix at large L is bound by writing its L * L
floats to fresh memory, not by arithmetic.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F

from clfd import metrics

LANES = {"avx512": 16, "avx2": 8, "baseline": 4}


def numpy_nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    block = max(1, (64 << 20) // (4 * b.size))
    out = np.empty(len(a), dtype=np.int64)
    for s in range(0, len(a), block):
        diff = a[s : s + block, None, :] - b[None, :, :]
        out[s : s + block] = np.einsum("ijk,ijk->ij", diff, diff).argmin(axis=1)
    return out


def numpy_cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return a @ b.T


def torch_nearest(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.cdist(a, b).argmin(dim=1)


def torch_cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.normalize(a, dim=1) @ F.normalize(b, dim=1).T


def best_times(
    fns: dict[str, Callable[[], object]], budget_s: float = 3.0, max_rounds: int = 20
) -> dict[str, float]:
    """Best time of each function, timed in interleaved rounds so that a change in the
    machine's load (another process starting) weighs on every contender alike."""
    for fn in fns.values():
        fn()  # warm-up
    best = dict.fromkeys(fns, float("inf"))
    start = time.perf_counter()
    for _ in range(max_rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
        if time.perf_counter() - start > budget_s:
            break
    return best


def cpu_clock_ghz() -> tuple[float, str]:
    mhz, model = 0.0, "unknown CPU"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("cpu MHz") and not mhz:
                mhz = float(line.split(":")[1])
            if line.startswith("model name") and model == "unknown CPU":
                model = line.split(":", 1)[1].strip()
    return mhz / 1000, model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--dim", type=int, default=32)
    parser.add_argument("--ops", nargs="+", choices=["nearest", "cosine"], default=None)
    args = parser.parse_args()
    ops = args.ops or ["nearest", "cosine"]

    paths = metrics.instruction_sets()
    ghz, model = cpu_clock_ghz()
    cores = len(os.sched_getaffinity(0))
    path_peak = {p: cores * LANES[p] * 2 * 2 * ghz for p in paths}
    peak = path_peak[paths[0]]
    print(f"CPU: {model}; {cores} cores; load average {os.getloadavg()[0]:.2f}")
    print(f"kernel paths here: {', '.join(paths)} (default: {metrics.instruction_set()})")
    print(f"torch threads: {torch.get_num_threads()}")
    print(
        f"peak estimate: {peak:.0f} GFLOP/s ({cores} cores x {LANES[paths[0]]} f32 lanes "
        f"({paths[0]}) x 2 (FMA) x 2 units x {ghz:.2f} GHz)"
    )
    header = (
        f"{'L':>6} {'path':>9} {'ms':>9} {'numpy ms':>9} {'torch ms':>9} "
        f"{'x numpy':>8} {'x torch':>8} {'GFLOP/s':>8} {'% peak':>7} {'% path':>7}"
    )
    rng = np.random.default_rng(0)
    for op in ops:
        ours_fn = {"nearest": metrics.nearest_neighbours, "cosine": metrics.cosine_similarity}[op]
        np_fn = {"nearest": numpy_nearest, "cosine": numpy_cosine}[op]
        torch_fn = {"nearest": torch_nearest, "cosine": torch_cosine}[op]
        title = {
            "nearest": "nearest neighbours (one alignment-error pair)",
            "cosine": "cosine-similarity matrix",
        }[op]
        print(f"\n{title}, D = {args.dim}\n{header}")
        for length in args.lengths:
            a = rng.standard_normal((length, args.dim), dtype=np.float32)
            b = rng.standard_normal((length, args.dim), dtype=np.float32)
            ta, tb = torch.from_numpy(a), torch.from_numpy(b)
            want = torch_fn(ta, tb).numpy()
            slow_numpy = op == "nearest" and length > 1000  # seconds per call at L = 10000
            fns: dict[str, Callable[[], object]] = {"torch": partial(torch_fn, ta, tb)}
            if not slow_numpy:
                fns["numpy"] = partial(np_fn, a, b)
            fns.update({path: partial(ours_fn, a, b, isa=path) for path in paths})
            times = best_times(fns)
            if slow_numpy:
                t0 = time.perf_counter()
                np_fn(a, b)
                times["numpy"] = time.perf_counter() - t0
            t_numpy, t_torch = times["numpy"], times["torch"]
            flops = 2 * length * length * args.dim
            for path in paths:
                got = ours_fn(a, b, isa=path)
                if op == "nearest":
                    agree = float(np.mean(got[0] == want))
                    note = "" if agree > 0.999 else f"  (index agreement with torch {agree:.4f})"
                else:
                    err = float(np.abs(got - want).max())
                    note = "" if err < 1e-4 else f"  (max difference from torch {err:.2g})"
                t = times[path]
                gflops = flops / t / 1e9
                print(
                    f"{length:>6} {path:>9} {t * 1e3:>9.3f} {t_numpy * 1e3:>9.2f} "
                    f"{t_torch * 1e3:>9.3f} {t_numpy / t:>8.1f} {t_torch / t:>8.2f} "
                    f"{gflops:>8.1f} {100 * gflops / peak:>6.1f}% "
                    f"{100 * gflops / path_peak[path]:>6.1f}%" + note
                )
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
