"""The evaluation suite of self-supervised temporal representation learning, on frozen
embeddings: ``clfd evaluate --suite`` and a section of the reproduction report.

Temporal Cycle-Consistency (Dwibedi et al., CVPR 2019) and the work after it judge embeddings
by four numbers; we compute them on the simulator's ground-truth phases (the scripted
demonstrator's approach, descend, close, lift, carry, lower, open, retreat: ``clfd.PHASES``),
so no label is drawn by hand.

- **Phase classification** with 10 %, 50 % and 100 % of the labels: a classifier on frozen
  embeddings, fitted on every frame of that fraction of the train demos and scored on every
  frame of the test demos; for the seen cameras, the unseen cameras, and trained on seen,
  tested on unseen (``seen->unseen``, the viewpoint-invariance test). TCC fits an SVM on a
  fraction of the training *videos*; we draw a fraction of the train *demos* the same way,
  but fit a linear softmax probe (:func:`clfd.evaluate.classify`; features standardised),
  since the project carries no SVM library.
- **Phase progression**: a linear regression (least squares with a bias) from the embedding to
  how far through its phase a frame is, ``(t - start) / (length - 1)`` in ``[0, 1]``, scored by
  R^2 on the test frames (``within_phase``, the definition of TCC's paper text). TCC's code
  regresses another target, the signed distance of the frame to the end of each phase but the
  last, over the video's length, R^2 averaged over those outputs: reported as ``to_events``.
- **Kendall's tau** of nearest-neighbour alignment (TCC's definition, see
  :func:`clfd.metrics.kendall_tau`), averaged over every ordered pair of distinct test demos
  seen from one camera (``across_demos``, TCC's setting) and over every ordered pair of
  distinct cameras of one test demo (``across_cameras``). Undefined pairs (every frame matched
  to one frame) are left out, as TCC leaves out its NaNs; the count of pairs used is reported.
- **Retrieval**: precision at K (5, 10, 15) of phase labels (``phase``, the "fine-grained frame
  retrieval" AP@K of Haresh et al., CVPR 2021 (LAV): the fraction of the K nearest train frames
  whose phase is the query's), with query frames from the test demos and the gallery the train
  demos' seen cameras; and, needing no labels, ``sync``: with query and gallery both the test
  demos, a hit is a frame of another camera of the same demo within 2.5 % of its length in
  time (the synchronisation the data set has by construction).

Nearest neighbours (Kendall's tau and retrieval) run on the Rust kernels, on L2-normalised
embeddings, the geometry every method here is trained and validated in (TCC uses raw ones).
Every classification figure comes with a 95 % t-interval over label-draw seeds (``seeds``);
across training seeds the report takes intervals over runs (:func:`summarise`).

Imported video has no phases: the suite says so (``phases: false`` and ``skipped``) and runs
Kendall's tau and synchronisation retrieval, which need none.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from torch import nn

import clfd
from clfd import metrics, rundir
from clfd.config import TrainConfig
from clfd.data import DemoStore, fixed_cameras
from clfd.embed import Encoder, load_checkpoint
from clfd.evaluate import CLASSIFIER_EPOCHS, classify, mean_interval, unit_rows
from clfd.sampling import FrameIndex

__all__ = [
    "LABEL_FRACTIONS",
    "RETRIEVAL_K",
    "demo_phases",
    "event_progress",
    "kendall_taus",
    "phase_classification",
    "phase_progress",
    "phase_progression",
    "phase_retrieval",
    "evaluate_runs",
    "r_squared",
    "report_section",
    "run_suite",
    "summarise",
    "sync_retrieval",
]

LABEL_FRACTIONS = (0.1, 0.5, 1.0)
RETRIEVAL_K = (5, 10, 15)
# name -> (cameras the classifier or regressor is fitted on, cameras it is tested on)
GROUPS = {
    "seen": ("seen", "seen"),
    "unseen": ("unseen", "unseen"),
    "seen->unseen": ("seen", "unseen"),
}
SYNC_WINDOW = 0.025  # fraction of the demo's length


# ----------------------------------------------------------------------------------------------
# Labels from the simulator


def demo_phases(store: DemoStore, demos: Sequence[int]) -> list[np.ndarray] | str:
    """The phase of every step of each demo (int64 positions in ``clfd.PHASES``), or, where a
    demo has none, a sentence saying why."""
    infos = store.demos()
    out = []
    for d in demos:
        if not infos[d]["has_robot_state"]:
            return (
                f"demo {infos[d]['index']} has no robot state (imported video?), hence no "
                "phase labels"
            )
        phase = store.states(d)["phase"].astype(np.int64)
        if (phase < 0).any():
            return (
                f"demo {infos[d]['index']} was written before phases were recorded: "
                "regenerate the data set (clfd gen-demos) for phase labels"
            )
        out.append(phase)
    return out


def _runs(phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and length of every run of equal values, and each frame's run number."""
    starts = np.flatnonzero(np.r_[True, phases[1:] != phases[:-1]])
    lengths = np.diff(np.r_[starts, len(phases)])
    return starts, lengths


def phase_progress(phases: np.ndarray) -> np.ndarray:
    """How far through its phase each frame is: ``(t - start) / (length - 1)`` of the run of
    equal phases holding it (0 at its first frame, 1 at its last; 0 for a run of one)."""
    phases = np.asarray(phases)
    if phases.ndim != 1 or len(phases) == 0:
        raise clfd.InvalidInputError(f"phases: expected a non-empty 1-d array, got {phases.shape}")
    starts, lengths = _runs(phases)
    run = np.repeat(np.arange(len(starts)), lengths)
    t = np.arange(len(phases))
    return (t - starts[run]) / np.maximum(lengths[run] - 1, 1)


def event_progress(phases: np.ndarray, num_phases: int = len(clfd.PHASES)) -> np.ndarray:
    """TCC's code's progression targets, ``L x (num_phases - 1)``: for each phase but the
    last, ``(t - its last frame) / L``.

    Raises:
        InvalidInputError: a phase (other than the last) the demo never enters.
    """
    phases = np.asarray(phases)
    t = np.arange(len(phases), dtype=np.float64)
    columns = []
    for k in range(num_phases - 1):
        where = np.flatnonzero(phases == k)
        if len(where) == 0:
            raise clfd.InvalidInputError(f"phases: phase {k} ({clfd.PHASES[k]}) never occurs")
        columns.append((t - where[-1]) / len(phases))
    return np.stack(columns, axis=1)


# ----------------------------------------------------------------------------------------------
# The metrics, on embeddings


def r_squared(truth: np.ndarray, predicted: np.ndarray) -> float:
    """Coefficient of determination, averaged uniformly over output columns (as
    scikit-learn's ``r2_score`` does); a constant column scores 1 if predicted exactly, else 0."""
    y = np.asarray(truth, dtype=np.float64).reshape(len(truth), -1)
    p = np.asarray(predicted, dtype=np.float64).reshape(len(truth), -1)
    residual = ((y - p) ** 2).sum(0)
    total = ((y - y.mean(0)) ** 2).sum(0)
    scores = np.where(total > 0, 1 - residual / np.where(total > 0, total, 1), residual == 0)
    return float(scores.mean())


def _linear_fit(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    design = np.c_[x.astype(np.float64), np.ones(len(x))]
    coef, *_ = np.linalg.lstsq(design, y.astype(np.float64), rcond=None)
    return coef


def _linear_predict(coef: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.c_[x.astype(np.float64), np.ones(len(x))] @ coef


def phase_progression(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray
) -> float:
    """R^2 on the test rows of a least-squares linear regression (with bias) fitted on the
    training rows."""
    return r_squared(test_y, _linear_predict(_linear_fit(train_x, train_y), test_x))


def kendall_taus(sequences: Sequence[np.ndarray], pairs: np.ndarray) -> dict[str, Any]:
    """Mean Kendall's tau over the defined values of ``pairs`` (rows of sequence indices),
    with how many pairs there were and how many were defined."""
    taus = metrics.kendall_tau_pairs(sequences, pairs)
    defined = taus[~np.isnan(taus)]
    return {
        "tau": float(defined.mean()) if len(defined) else float("nan"),
        "pairs": len(taus),
        "defined": len(defined),
    }


def _ordered_pairs(n: int) -> np.ndarray:
    q, r = np.where(~np.eye(n, dtype=bool))
    return np.stack([q, r], axis=1)


def phase_retrieval(
    query: np.ndarray,
    query_labels: np.ndarray,
    gallery: np.ndarray,
    gallery_labels: np.ndarray,
    ks: Sequence[int] = RETRIEVAL_K,
) -> dict[str, float]:
    """Precision at each K: the mean over query rows of the fraction of their K nearest
    gallery rows (Rust kernel) with the query's label."""
    index, _ = metrics.k_nearest_neighbours(query, gallery, max(ks))
    hits = gallery_labels[index] == np.asarray(query_labels)[:, None]
    return {f"p@{k}": float(hits[:, :k].mean()) for k in ks}


def sync_retrieval(
    embeddings: Sequence[Sequence[np.ndarray]],
    ks: Sequence[int] = RETRIEVAL_K,
    window: float = SYNC_WINDOW,
) -> dict[str, float]:
    """Label-free retrieval over ``embeddings[d][c]`` (demo, camera): for every frame, its K
    nearest among the frames of the *other* cameras of every demo; a hit is one of the same
    demo within ``window`` of its length in time. Precision at each K."""
    cameras = len(embeddings[0])
    if cameras < 2:
        raise clfd.InvalidInputError("sync retrieval needs at least 2 cameras")
    out = {f"p@{k}": 0.0 for k in ks}
    total = 0
    for c in range(cameras):
        query = np.concatenate([views[c] for views in embeddings])
        q_demo = np.concatenate([np.full(len(v[c]), d) for d, v in enumerate(embeddings)])
        q_step = np.concatenate([np.arange(len(v[c])) for v in embeddings])
        parts = [(d, o) for d in range(len(embeddings)) for o in range(cameras) if o != c]
        gallery = np.concatenate([embeddings[d][o] for d, o in parts])
        g_demo = np.concatenate([np.full(len(embeddings[d][o]), d) for d, o in parts])
        g_step = np.concatenate([np.arange(len(embeddings[d][o])) for d, o in parts])
        lengths = np.array([len(v[c]) for v in embeddings])[q_demo]
        tolerance = np.maximum(1, np.round(window * lengths))
        index, _ = metrics.k_nearest_neighbours(query, gallery, max(ks))
        hits = (g_demo[index] == q_demo[:, None]) & (
            np.abs(g_step[index] - q_step[:, None]) <= tolerance[:, None]
        )
        for k in ks:
            out[f"p@{k}"] += float(hits[:, :k].sum(1).mean() / k) * len(query)
        total += len(query)
    return {key: value / total for key, value in out.items()}


def phase_classification(
    train_x: np.ndarray,
    train_y: np.ndarray,
    train_demo: np.ndarray,
    test_x: np.ndarray,
    test_y: np.ndarray,
    *,
    fraction: float,
    seed: int,
    epochs: int = CLASSIFIER_EPOCHS,
) -> float:
    """Accuracy (percent) on the test rows of a linear probe fitted on the training rows of
    ``ceil(fraction * demos)`` train demos (at least 1) drawn with ``seed``."""
    demos = np.unique(train_demo)
    keep = max(1, math.ceil(fraction * len(demos)))
    chosen = np.random.default_rng([seed, 20, keep]).choice(demos, keep, replace=False)
    rows = np.isin(train_demo, chosen)
    predicted = classify(
        train_x[rows], train_y[rows], test_x, hidden=None, epochs=epochs, seed=seed
    )
    return float(100 * (predicted == test_y).mean())


# ----------------------------------------------------------------------------------------------
# The suite of one encoder


def _flat(per_demo: list[list[np.ndarray]], cameras: Sequence[int]) -> np.ndarray:
    return np.concatenate([views[c] for views in per_demo for c in cameras])


def _per_frame(
    values: Sequence[np.ndarray], per_demo: list[list[np.ndarray]], cameras: Sequence[int]
) -> np.ndarray:
    """``values[d]`` (one entry per step of demo ``d``) repeated per camera, in ``_flat``'s
    row order."""
    return np.concatenate([values[d] for d in range(len(per_demo)) for _ in cameras])


def run_suite(
    encoder: nn.Module,
    config: TrainConfig,
    store: DemoStore,
    *,
    seen: Sequence[str],
    seeds: Sequence[int] = (0, 1, 2),
    classifier_epochs: int = CLASSIFIER_EPOCHS,
    progress: bool = False,
) -> dict[str, Any]:
    """Every figure of the suite for one encoder (see the module): a JSON-ready dict with
    ``phases`` (whether the data had labels), ``skipped`` (what could not run, and why),
    ``classification[fraction][group]`` (mean accuracy with its interval over ``seeds``),
    ``progression[group]``, ``kendall_tau``, ``retrieval``.

    Raises:
        InvalidInputError: ``seen`` names a camera the store lacks, or no seeds.
    """
    cameras = fixed_cameras(store)  # random training cameras are neither seen nor unseen
    unknown = sorted(set(seen) - set(cameras))
    if unknown:
        raise clfd.InvalidInputError(f"seen cameras {unknown} are not in the data set {cameras}")
    if not seeds:
        raise clfd.InvalidInputError("seeds: need at least one label-draw seed")
    seen_idx = [cameras.index(c) for c in seen]
    unseen_idx = [i for i in range(len(cameras)) if i not in seen_idx]
    group_cams = {"seen": seen_idx, "unseen": unseen_idx}
    inference = Encoder(encoder, config)
    test_demos = FrameIndex(store, "test").demos
    test = unit_rows(inference.embed_demos(store, test_demos, cameras, progress=progress))
    result: dict[str, Any] = {
        "seen": list(seen),
        "unseen": [cameras[i] for i in unseen_idx],
        "seeds": list(seeds),
        "skipped": [],
    }

    # Kendall's tau and sync retrieval: no labels needed.
    across_demos = {}
    for name, idx in group_cams.items():
        if not idx or len(test) < 2:
            continue
        parts = [kendall_taus([views[c] for views in test], _ordered_pairs(len(test))) for c in idx]
        used = [p for p in parts if p["defined"]]
        across_demos[name] = {
            "tau": float(np.mean([p["tau"] for p in used])) if used else float("nan"),
            "pairs": sum(p["pairs"] for p in parts),
            "defined": sum(p["defined"] for p in parts),
        }
    sequences = [view for views in test for view in views]
    c = len(cameras)
    pairs = np.concatenate([_ordered_pairs(c) + d * c for d in range(len(test))])
    result["kendall_tau"] = {
        "across_demos": across_demos,
        "across_cameras": kendall_taus(sequences, pairs),
    }
    result["retrieval"] = {"sync": sync_retrieval(test)} if c >= 2 else {}
    if len(test) < 2:
        result["skipped"].append("Kendall's tau across demos: fewer than 2 test demos")

    train_demos = FrameIndex(store, "train").demos
    phases = demo_phases(store, train_demos + test_demos)
    result["phases"] = not isinstance(phases, str)
    if isinstance(phases, str):
        result["skipped"].append(f"phase classification, progression and retrieval: {phases}")
        return result
    train_phases, test_phases = phases[: len(train_demos)], phases[len(train_demos) :]
    train = unit_rows(inference.embed_demos(store, train_demos, cameras, progress=progress))
    targets = {
        "within_phase": (
            [phase_progress(p) for p in train_phases],
            [phase_progress(p) for p in test_phases],
        ),
        "to_events": (
            [event_progress(p) for p in train_phases],
            [event_progress(p) for p in test_phases],
        ),
    }
    classification: dict[str, dict[str, Any]] = {}
    progression: dict[str, dict[str, float]] = {}
    retrieval: dict[str, dict[str, float]] = {}
    for group, (fit_on, test_on) in GROUPS.items():
        fit_idx, test_idx = group_cams[fit_on], group_cams[test_on]
        if not fit_idx or not test_idx:
            result["skipped"].append(f"{group}: no {fit_on if not fit_idx else test_on} cameras")
            continue
        tr_x, te_x = _flat(train, fit_idx), _flat(test, test_idx)
        tr_y, te_y = (
            _per_frame(train_phases, train, fit_idx),
            _per_frame(test_phases, test, test_idx),
        )
        tr_demo = _per_frame(
            [np.full(len(p), d) for d, p in enumerate(train_phases)], train, fit_idx
        )
        for fraction in LABEL_FRACTIONS:
            accuracies = [
                phase_classification(
                    tr_x,
                    tr_y,
                    tr_demo,
                    te_x,
                    te_y,
                    fraction=fraction,
                    seed=s,
                    epochs=classifier_epochs,
                )
                for s in seeds
            ]
            cell = mean_interval(accuracies, bounds=(0.0, 100.0))
            cell["test_frames"] = len(te_y)
            classification.setdefault(f"{fraction:g}", {})[group] = cell
        progression[group] = {
            name: phase_progression(
                tr_x,
                _per_frame(fit_t, train, fit_idx),
                te_x,
                _per_frame(test_t, test, test_idx),
            )
            for name, (fit_t, test_t) in targets.items()
        }
        if fit_on == "seen":  # the gallery is always the train demos' seen cameras
            retrieval[group if group != "seen->unseen" else "unseen"] = phase_retrieval(
                te_x, te_y, tr_x, tr_y
            )
    result["classification"] = classification
    result["progression"] = progression
    result["retrieval"]["phase"] = retrieval
    return result


# ----------------------------------------------------------------------------------------------
# Across runs, and the report


def _leaves(tree: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], float]:
    if isinstance(tree, Mapping):
        if "mean" in tree and "n" in tree:  # an interval over label seeds: its mean
            return {prefix: float(tree["mean"])}
        out: dict[tuple[str, ...], float] = {}
        for k, v in tree.items():
            if k in ("pairs", "defined", "test_frames", "n", "std", "ci95"):
                continue
            out.update(_leaves(v, (*prefix, str(k))))
        return out
    if isinstance(tree, bool) or not isinstance(tree, int | float):
        return {}
    return {prefix: float(tree)}


def summarise(runs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Every figure of several :func:`run_suite` results (one per training seed), as
    ``"a/b/c" -> mean_interval`` over the runs that have it (NaNs left out)."""
    values: dict[tuple[str, ...], list[float]] = {}
    for run in runs:
        for key, v in _leaves(
            {
                k: run[k]
                for k in ("classification", "progression", "kendall_tau", "retrieval")
                if k in run
            }
        ).items():
            if not math.isnan(v):
                values.setdefault(key, []).append(v)
    return {"/".join(k): mean_interval(v) for k, v in sorted(values.items()) if v}


def _cell(summary: Mapping[str, Any] | None, scale: float = 1.0, digits: int = 2) -> str:
    if summary is None:
        return "-"
    mean = summary["mean"] * scale
    if summary["ci95"] is None:
        return f"{mean:.{digits}f}"
    lo, hi = (x * scale for x in summary["ci95"])
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def report_section(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """Markdown lines of the report's suite section: ``results[label]`` holds the
    :func:`run_suite` dicts of one method's runs (one per seed)."""
    lines = [
        "## Temporal evaluation suite (TCC's, on ground-truth phases)",
        "",
        "Frozen embeddings, L2-normalised; definitions in `clfd.suite` (TCC, Dwibedi et al. "
        "2019; retrieval as LAV, Haresh et al. 2021). Each cell: mean over training seeds "
        "[95 % t-interval]; within one run, classification is first averaged over label-draw "
        "seeds.",
        "",
    ]
    if not results:
        return [*lines, "No runs to evaluate.", ""]
    summaries = {label: summarise(runs) for label, runs in results.items()}
    first = next(iter(results.values()))[0]
    for note in first.get("skipped", []):
        lines.append(f"- skipped: {note}")
    if first.get("skipped"):
        lines.append("")
    if first.get("phases"):
        groups = [
            g for g in GROUPS if any(f"classification/1/{g}" in s for s in summaries.values())
        ]
        header = [f"{g} {int(100 * f)} %" for g in groups for f in LABEL_FRACTIONS]
        lines += ["Phase classification accuracy [%] (8 phases):", ""]
        lines += ["| method | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
        for label, s in summaries.items():
            cells = [
                _cell(s.get(f"classification/{f:g}/{g}"), digits=1)
                for g in groups
                for f in LABEL_FRACTIONS
            ]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += ["", "Phase progression R^2 (within phase; to events, TCC's code):", ""]
        lines += ["| method | " + " | ".join(f"{g} within | {g} events" for g in groups) + " |"]
        lines.append("|---" * (2 * len(groups) + 1) + "|")
        for label, s in summaries.items():
            cells = [
                _cell(s.get(f"progression/{g}/{t}"), digits=3)
                for g in groups
                for t in ("within_phase", "to_events")
            ]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["Kendall's tau and retrieval precision (P@K):", ""]
    columns = [
        ("tau across demos (seen)", "kendall_tau/across_demos/seen/tau"),
        ("tau across demos (unseen)", "kendall_tau/across_demos/unseen/tau"),
        ("tau across cameras", "kendall_tau/across_cameras/tau"),
        ("sync P@5", "retrieval/sync/p@5"),
    ]
    if first.get("phases"):
        columns += [
            ("phase P@5 seen", "retrieval/phase/seen/p@5"),
            ("phase P@10 unseen", "retrieval/phase/unseen/p@10"),
        ]
    lines += [
        "| method | " + " | ".join(c for c, _ in columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for label, s in summaries.items():
        lines.append(
            f"| {label} | " + " | ".join(_cell(s.get(k), digits=3) for _, k in columns) + " |"
        )
    return [*lines, ""]


def dumps(result: Mapping[str, Any]) -> str:
    """JSON with NaN written as null."""

    def clean(x: Any) -> Any:
        if isinstance(x, float) and math.isnan(x):
            return None
        if isinstance(x, Mapping):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(result), indent=2)


# Bump when a suite result changes shape: cached results of another format are recomputed.
SUITE_FORMAT = 1


def evaluate_runs(
    out: pathlib.Path,
    store: DemoStore,
    runs: Sequence[tuple[str, str, int]],
    *,
    seen: Sequence[str],
    seeds: Sequence[int],
    say: Any = None,
) -> dict[str, list[dict[str, Any]]]:
    """The suite of every ``(method, encoder, seed)`` run under ``out/runs/<name>/best.pt``,
    grouped by ``method/encoder``; each cached in ``out/eval/suite-<name>.json`` and reused
    while it is newer than its checkpoint (the report's step 3 calls this)."""
    grouped: dict[str, list[dict[str, Any]]] = {}
    for method, encoder_name, seed in runs:
        name = f"{method}-{encoder_name}-s{seed}"
        best = out / "runs" / name / "best.pt"
        cached = out / "eval" / f"suite-{name}.json"
        result = None
        if cached.exists() and cached.stat().st_mtime >= best.stat().st_mtime:
            result = rundir.read_cache(cached, SUITE_FORMAT)
        if result is None:
            if say:
                say(f"[3/5] temporal suite: {name}")
            encoder, config = load_checkpoint(best)
            result = {
                "format": SUITE_FORMAT,
                **run_suite(encoder, config, store, seen=seen, seeds=seeds),
            }
            cached.parent.mkdir(parents=True, exist_ok=True)
            partial = cached.with_name(cached.name + ".partial")
            with rundir.open_new(partial, "w") as f:
                f.write(dumps(result))
            os.replace(partial, cached)  # a kill never leaves half a cache
        grouped.setdefault(f"{method}/{encoder_name}", []).append(_nan_from_null(result))
    return grouped


def _nan_from_null(tree: Any) -> Any:
    if tree is None:
        return float("nan")
    if isinstance(tree, Mapping):
        return {k: _nan_from_null(v) if k not in ("std", "ci95") else v for k, v in tree.items()}
    if isinstance(tree, list):
        return [_nan_from_null(v) for v in tree]
    return tree
