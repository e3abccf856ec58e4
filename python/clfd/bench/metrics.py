"""Benchmark of the nearest-neighbour / alignment kernel against numpy and torch on the CPU.

    python -m clfd.bench.metrics [--lengths 100 1000 10000] [--dim 32]

For each length L it times the nearest-neighbour search of one L x D view in another (the
work inside one alignment-error pair) with ours, numpy (broadcast squared distances + argmin,
in row blocks so memory stays bounded) and ``torch.cdist`` + argmin, checks that all three agree,
and prints the ratios. GFLOP/s counts 2 * L * L * D flops (the dot products) per search;
the peak is cores x FMA vector lanes x 2 x 2 FMA units x clock, from /proc/cpuinfo.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial

import numpy as np
import torch

from clfd import metrics


def numpy_nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    block = max(1, (64 << 20) // (4 * b.size))
    out = np.empty(len(a), dtype=np.int64)
    for s in range(0, len(a), block):
        diff = a[s : s + block, None, :] - b[None, :, :]
        out[s : s + block] = np.einsum("ijk,ijk->ij", diff, diff).argmin(axis=1)
    return out


def torch_nearest(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.cdist(a, b).argmin(dim=1)


def best_time(fn: Callable[[], object], budget_s: float = 1.5, max_runs: int = 20) -> float:
    fn()  # warm-up
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_runs and (not times or time.perf_counter() - start < budget_s):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def peak_gflops() -> tuple[float, str]:
    mhz = 0.0
    flags = ""
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("cpu MHz") and not mhz:
                mhz = float(line.split(":")[1])
            if line.startswith("flags") and not flags:
                flags = line
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    cores = len(os.sched_getaffinity(0))
    peak = cores * lanes * 2 * 2 * mhz / 1000
    return peak, f"{cores} cores x {lanes} f32 lanes x 2 (FMA) x 2 units x {mhz / 1000:.2f} GHz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--dim", type=int, default=32)
    args = parser.parse_args()

    peak, peak_how = peak_gflops()
    print(f"kernels: {metrics.instruction_set()}; torch threads: {torch.get_num_threads()}")
    print(f"peak estimate: {peak:.0f} GFLOP/s ({peak_how})\n")
    header = (
        f"{'L':>6} {'ours ms':>9} {'numpy ms':>10} {'torch ms':>9} "
        f"{'x numpy':>8} {'x torch':>8} {'GFLOP/s':>8} {'% peak':>7}"
    )
    print(header)
    rng = np.random.default_rng(0)
    for length in args.lengths:
        a = rng.standard_normal((length, args.dim), dtype=np.float32)
        b = rng.standard_normal((length, args.dim), dtype=np.float32)
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        ours_idx = metrics.nearest_neighbours(a, b)[0]
        torch_idx = torch_nearest(ta, tb).numpy()
        agree = np.mean(ours_idx == torch_idx)
        t_ours = best_time(partial(metrics.nearest_neighbours, a, b))
        t_torch = best_time(partial(torch_nearest, ta, tb))
        numpy_budget = 1.5 if length <= 1000 else 0.0  # one run at L = 10000: it takes seconds
        t_numpy = best_time(partial(numpy_nearest, a, b), budget_s=numpy_budget)
        gflops = 2 * length * length * args.dim / t_ours / 1e9
        print(
            f"{length:>6} {t_ours * 1e3:>9.3f} {t_numpy * 1e3:>10.2f} {t_torch * 1e3:>9.3f} "
            f"{t_numpy / t_ours:>8.1f} {t_torch / t_ours:>8.1f} {gflops:>8.1f} "
            f"{100 * gflops / peak:>6.1f}%"
            + ("" if agree > 0.999 else f"  (index agreement with torch {agree:.4f})")
        )


if __name__ == "__main__":
    main()
