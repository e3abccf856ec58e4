"""Evaluation of trained encoders: test-split alignment error, stage classification on frozen
embeddings (the paper's Table 2), the statistics the report's verdicts rest on, and the
pictures of the report.

    >>> encoder = Encoder.load("runs/clfd-resnet18-s0/best.pt")
    >>> alignment_error(encoder, store, ["front", "top", "overhead"])
    {'normalised': 12.1, 'raw': 13.0}
    >>> model, config = encoder.model, encoder.config
    >>> stages = StageSet.draw(store, images=4000, test_images=200, seed=0)
    >>> stage_classification(encoder, config, store, stages, seen=["front", "top", "overhead"])

Stage classification follows the paper and its authors' code: one classifier per camera group,
trained and tested within it (``seen``, ``seen+unseen``, ``unseen``). The column that tests
viewpoint invariance is ``seen->unseen``: trained on the seen cameras only, tested on the
unseen ones. Every accuracy comes with its test count, a 95 % Wilson interval and its counts
per test demo (for :func:`demo_bootstrap`, the interval the report uses: test images of one demo
are not independent) and per demonstrator phase. :func:`stage_baselines` classifies the same
rows from what a trained encoder is measured against: untrained encoders, raw pixels and the
frame's time alone.
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from clfd import PHASES, InvalidInputError, metrics
from clfd.config import TrainConfig
from clfd.data import DemoStore
from clfd.embed import Encoder, preprocess
from clfd.encoders import build_encoder
from clfd.plots import pyplot, save_curves
from clfd.sampling import FrameIndex, Preprocess

__all__ = [
    "STAGE_GROUPS",
    "alignment_error",
    "alignment_error_groups",
    "alignment_errors",
    "StageSet",
    "classify",
    "camera_proportion",
    "classify_stages",
    "compare",
    "demo_proportion",
    "demo_bootstrap",
    "mean_interval",
    "plot_alignment_curves",
    "plot_embedding_projection",
    "plot_nearest_neighbours",
    "pixel_rows",
    "preprocess_for",
    "stage_baselines",
    "stage_classification",
    "time_rows",
    "split_alignment_error",
    "unit_rows",
    "wilson_interval",
]

# name -> (cameras the classifier is trained on, cameras it is tested on)
# Full-batch epochs of every classifier fitted on frozen features: the stage classifier, its
# baselines and the suite's phase probe.
CLASSIFIER_EPOCHS = 500

STAGE_GROUPS = {
    "seen": ("seen", "seen"),
    "seen+unseen": ("all", "all"),
    "unseen": ("unseen", "unseen"),
    "seen->unseen": ("seen", "unseen"),
}


def preprocess_for(config: TrainConfig, store: DemoStore) -> Preprocess:
    """The evaluation preprocessing of a trained encoder for ``store``'s frames (its input
    size, no augmentation): :func:`clfd.embed.preprocess`."""
    return preprocess(config, store.width)


def unit_rows(embeddings: list[list[np.ndarray]]) -> list[list[np.ndarray]]:
    """The same nested embeddings, each row L2-normalised (zero rows stay zero)."""
    return [
        [v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12) for v in views]
        for views in embeddings
    ]


def alignment_errors(embeddings: list[list[np.ndarray]]) -> dict[str, float]:
    """Alignment error (percent) over every ordered camera pair of every demo, in the two
    geometries: ``normalised`` (the rule for every method: nearest neighbours of L2-normalised
    embeddings, i.e. by cosine similarity, the geometry all three losses train in) and ``raw``."""
    return {
        "normalised": float(metrics.alignment_error_set(unit_rows(embeddings))),
        "raw": float(metrics.alignment_error_set(embeddings)),
    }


def alignment_error_groups(
    embeddings: list[list[np.ndarray]], cameras: Sequence[str], seen: Sequence[str]
) -> dict[str, float]:
    """Alignment error (percent, L2-normalised embeddings) by kind of camera pair, from
    ``embeddings[demo][camera]`` over ``cameras``: ``seen<->seen`` (every ordered pair of seen
    cameras: the Table 1 figure), ``seen<->unseen`` (every ordered pair of one seen and one
    unseen camera, both ways: do the features match a view the encoder never saw?) and
    ``seen<->CAMERA`` per unseen camera. Means over the pairs of every demo."""
    _, pairs = metrics.alignment_error_set(unit_rows(embeddings), return_pairs=True)
    is_seen = np.array([c in seen for c in cameras])
    query, reference = pairs[:, 1].astype(int), pairs[:, 2].astype(int)
    groups = {
        "seen<->seen": is_seen[query] & is_seen[reference],
        "seen<->unseen": is_seen[query] != is_seen[reference],
    }
    for c, name in enumerate(cameras):
        if not is_seen[c]:
            groups[f"seen<->{name}"] = (is_seen[query] & (reference == c)) | (
                (query == c) & is_seen[reference]
            )
    return {name: float(pairs[rows, 3].mean()) for name, rows in groups.items() if rows.any()}


def alignment_error(
    encoder: Encoder, store: DemoStore, cameras: Sequence[str], split: str = "test"
) -> dict[str, float]:
    """:func:`alignment_errors` over every ordered pair of ``cameras`` of every demo of
    ``split``: the test figure, and the validation error training logs every epoch."""
    demos = FrameIndex(store, split).demos
    return alignment_errors(encoder.embed_demos(store, demos, cameras))


def split_alignment_error(
    encoder: nn.Module,
    config: TrainConfig,
    store: DemoStore,
    cameras: Sequence[str],
    split: str = "test",
) -> dict[str, float]:
    """:func:`alignment_error` of a network and the config it was trained with (as
    :func:`clfd.embed.load_checkpoint` gives them)."""
    return alignment_error(Encoder(encoder, config), store, cameras, split)


# ----------------------------------------------------------------------------------------------
# Statistics

# Two-sided 95 % quantiles of Student's t for 1..30 degrees of freedom (then the normal's).
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def mean_interval(
    values: Sequence[float], bounds: tuple[float, float] = (-np.inf, np.inf)
) -> dict[str, Any]:
    """``n``, ``mean`` and, where ``n >= 2``, the sample ``std`` and the 95 % t-interval of
    the mean (``ci95``, clipped to ``bounds``, the range the quantity can take); with one
    value there is no interval (``std``, ``ci95``: None)."""
    x = np.asarray(values, dtype=np.float64)
    out: dict[str, Any] = {"n": len(x), "mean": float(x.mean()), "std": None, "ci95": None}
    if len(x) >= 2:
        std = float(x.std(ddof=1))
        half = (_T95[len(x) - 2] if len(x) - 1 <= len(_T95) else 1.96) * std / np.sqrt(len(x))
        lo, hi = max(bounds[0], x.mean() - half), min(bounds[1], x.mean() + half)
        out.update(std=std, ci95=[float(lo), float(hi)])
    return out


def wilson_interval(correct: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a proportion, in percent."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = correct / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (float(max(0.0, 100 * (centre - half))), float(min(100.0, 100 * (centre + half))))


def compare(a: Sequence[float], b: Sequence[float], *, lower_is_better: bool) -> str:
    """``beats``, ``loses`` or ``tie within noise`` for two 95 % intervals ``(lo, hi)``: a
    verdict only where they do not overlap."""
    (a_lo, a_hi), (b_lo, b_hi) = a, b
    if a_hi < b_lo:
        return "beats" if lower_is_better else "loses"
    if b_hi < a_lo:
        return "loses" if lower_is_better else "beats"
    return "tie within noise"


@dataclass(frozen=True)
class StageSet:
    """The pick/place classification set: ``(demo, step, camera, label)`` rows, balanced over
    the two stages and every camera; training rows from the train and val demos, test rows
    from the test demos, so no test image shares a demo with a training image."""

    cameras: tuple[str, ...]
    train: np.ndarray  # N x 4 int64: demo position, step, camera index, label (0 pick, 1 place)
    test: np.ndarray

    @staticmethod
    def draw(
        store: DemoStore,
        *,
        images: int,
        test_images: int,
        seed: int = 0,
        cameras: Sequence[str] | None = None,
    ) -> StageSet:
        """``images`` rows in all (``test_images`` of them test rows), split evenly over 2
        stages x ``cameras`` (default: the store's).

        Raises:
            InvalidInputError: a demo without robot state (imported video has no stage labels), or
                fewer frames of a stage than asked for.
        """
        cameras = tuple(cameras or store.cameras)
        unknown = sorted(set(cameras) - set(store.cameras))
        if unknown:
            raise InvalidInputError(f"cameras {unknown} are not in the data set {store.cameras}")
        groups = 2 * len(cameras)
        if test_images < groups or images - test_images < groups:
            raise InvalidInputError(
                f"need at least {groups} training and {groups} test images (2 stages x "
                f"{len(cameras)} cameras), got {images - test_images} and {test_images}"
            )
        rng = np.random.default_rng(seed)
        infos = store.demos()
        no_state = [d["index"] for d in infos if not d["has_robot_state"]]
        if no_state:
            raise InvalidInputError(
                f"{store.path}: demos {no_state[:5]} have no robot state, hence no stage labels "
                "(imported video?): stage classification needs simulated demos"
            )
        pools = {}
        for part, splits in (("train", ("train", "val")), ("test", ("test",))):
            rows = []
            for position, info in enumerate(infos):
                if info["split"] in splits:
                    stage = store.states(position)["stage"].astype(np.int64)
                    rows.append(
                        np.stack(
                            [np.full(len(stage), position), np.arange(len(stage)), stage], axis=1
                        )
                    )
            if not rows:
                raise InvalidInputError(f"{store.path}: no {'/'.join(splits)} demos for stage rows")
            pools[part] = np.concatenate(rows)
        chosen = {}
        for part, total in (("train", images - test_images), ("test", test_images)):
            pool, out = pools[part], []
            for k in range(groups):
                label, camera = k % 2, k // 2
                n = total // groups + (1 if k < total % groups else 0)
                candidates = pool[pool[:, 2] == label]
                if len(candidates) == 0:
                    raise InvalidInputError(f"{store.path}: no {part} frames of stage {label}")
                pick = rng.choice(len(candidates), n, replace=n > len(candidates))
                rows = candidates[pick]
                out.append(np.stack([rows[:, 0], rows[:, 1], np.full(n, camera), rows[:, 2]], 1))
            chosen[part] = rng.permutation(np.concatenate(out))
        return StageSet(cameras, chosen["train"], chosen["test"])


def _embed_rows(
    encoder: Encoder, store: DemoStore, rows: np.ndarray, cameras: Sequence[str]
) -> np.ndarray:
    """The embeddings of :class:`StageSet` rows (demo, step, camera index, label)."""
    return encoder.embed_rows(
        store, rows[:, 0].tolist(), rows[:, 1].tolist(), [cameras[c] for c in rows[:, 2]]
    )


def classify(
    train_x: np.ndarray,
    train_y: np.ndarray,
    test_x: np.ndarray,
    *,
    hidden: int | None,
    epochs: int,
    seed: int,
) -> np.ndarray:
    """Predicted labels of ``test_x`` from a classifier fitted on ``(train_x, train_y)``:
    features standardised on the training rows, then an MLP with two fully connected layers
    (``hidden`` units) or, with ``hidden=None``, a linear probe; Adam, full batch."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    x = torch.from_numpy(((train_x - mean) / std).astype(np.float32))
    y = torch.from_numpy(np.asarray(train_y, dtype=np.int64))
    classes = int(y.max()) + 1
    torch.manual_seed(seed)
    dim = x.shape[1]
    model: nn.Module = (
        nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, classes))
        if hidden
        else nn.Linear(dim, classes)
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2 if hidden is None else 3e-3)
    for _ in range(epochs):  # full batch: a few thousand 32-d rows
        optimizer.zero_grad()
        nn.functional.cross_entropy(model(x), y).backward()
        optimizer.step()
    with torch.no_grad():
        test = torch.from_numpy(((test_x - mean) / std).astype(np.float32))
        return model.eval()(test).argmax(1).numpy()


def stage_classification(
    encoder: nn.Module,
    config: TrainConfig,
    store: DemoStore,
    stages: StageSet,
    *,
    seen: Sequence[str],
    epochs: int = CLASSIFIER_EPOCHS,
    hidden: int = 64,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Pick/place accuracy on an encoder's frozen embeddings: :func:`classify_stages` of
    them."""
    inference = Encoder(encoder, config)
    train_x = _embed_rows(inference, store, stages.train, stages.cameras)
    test_x = _embed_rows(inference, store, stages.test, stages.cameras)
    return classify_stages(
        train_x, test_x, store, stages, seen=seen, epochs=epochs, hidden=hidden, seed=seed
    )


PIXEL_SIDE = 16
"""The raw-pixel baseline's features: frames averaged down to 16 x 16 x 3."""


def pixel_rows(store: DemoStore, rows: np.ndarray, cameras: Sequence[str]) -> np.ndarray:
    """``N x 768``: the frames of :class:`StageSet` rows averaged down to
    :data:`PIXEL_SIDE` pixels a side, as floats in [0, 1] (:func:`classify` standardises)."""
    chunks = []
    for start in range(0, len(rows), 256):
        part = rows[start : start + 256]
        frames = store.read_batch(
            part[:, 0].tolist(), part[:, 1].tolist(), [cameras[c] for c in part[:, 2]]
        )
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
        chunks.append(nn.functional.adaptive_avg_pool2d(x, PIXEL_SIDE).flatten(1).numpy())
    return np.concatenate(chunks)


def time_rows(store: DemoStore, rows: np.ndarray) -> np.ndarray:
    """``N x 1``: how far through its demo each row's frame is (0 first, 1 last): the input of
    the time-only ceiling, which knows when but not what."""
    lengths = np.array([d["steps"] for d in store.demos()])
    return (rows[:, 1] / np.maximum(lengths[rows[:, 0]] - 1, 1))[:, None].astype(np.float32)


def stage_baselines(
    store: DemoStore,
    stages: StageSet,
    configs: Mapping[str, TrainConfig],
    *,
    seen: Sequence[str],
    epochs: int = CLASSIFIER_EPOCHS,
    hidden: int = 64,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """:func:`classify_stages` of what a trained encoder is measured against, by name:
    ``untrained-<encoder>`` (each of ``configs``, an encoder name -> the config of a run with
    it, randomly initialised from ``seed``), ``pixels`` (the frames averaged down to 16 x 16,
    standardised) and ``time`` (only how far through its demo a frame is: a ceiling for
    features that tell time without seeing the scene)."""
    out = {}
    for name, config in configs.items():
        torch.manual_seed(seed)
        model = build_encoder(config.encoder, embedding_dim=config.embedding_dim).eval()
        out[f"untrained-{name}"] = stage_classification(
            model, config, store, stages, seen=seen, epochs=epochs, hidden=hidden, seed=seed
        )
    for name, features in (
        ("pixels", lambda rows: pixel_rows(store, rows, stages.cameras)),
        ("time", lambda rows: time_rows(store, rows)),
    ):
        out[name] = classify_stages(
            features(stages.train), features(stages.test), store, stages,
            seen=seen, epochs=epochs, hidden=hidden, seed=seed,
        )  # fmt: skip
    return out


def classify_stages(
    train_x: np.ndarray,
    test_x: np.ndarray,
    store: DemoStore,
    stages: StageSet,
    *,
    seen: Sequence[str],
    epochs: int = CLASSIFIER_EPOCHS,
    hidden: int = 64,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Pick/place accuracy of features of the :class:`StageSet` rows (``train_x``,
    ``test_x``), ``result[classifier][group]`` for the MLP (``mlp``) and a linear probe
    (``linear``) and every group of :data:`STAGE_GROUPS`: a classifier per group, fitted on the
    group's training rows and scored on its test rows. Each cell holds ``accuracy``
    (percent), ``correct``, ``n`` (test images), ``ci95`` (Wilson, as if the images were
    independent), ``by_demo`` (``[correct, n]`` per test demo position, for a bootstrap over
    demos), ``by_phase`` (``[correct, n]`` per demonstrator phase, :data:`clfd.PHASES`) and
    ``by_camera`` (per test camera, ``{demo: [correct, n]}``: the seen->unseen accuracy of
    each unseen camera, with its own bootstrap); groups with no camera (no unseen cameras)
    are left out."""
    unknown = sorted(set(seen) - set(stages.cameras))
    if unknown:
        raise InvalidInputError(f"seen cameras {unknown} are not in the data set {stages.cameras}")
    seen_idx = [stages.cameras.index(c) for c in seen]
    cameras = {
        "seen": (np.isin(stages.train[:, 2], seen_idx), np.isin(stages.test[:, 2], seen_idx)),
        "all": (np.ones(len(stages.train), bool), np.ones(len(stages.test), bool)),
    }
    cameras["unseen"] = (~cameras["seen"][0], ~cameras["seen"][1])
    phase_of = {d: store.states(int(d))["phase"] for d in np.unique(stages.test[:, 0])}
    names = (*PHASES, "unknown")  # -1: files written before phases were recorded
    test_phases = np.array([phase_of[d][t] for d, t in stages.test[:, :2]], dtype=np.int64)
    result: dict[str, dict[str, dict[str, Any]]] = {"mlp": {}, "linear": {}}
    for group, (train_on, test_on) in STAGE_GROUPS.items():
        rows, test_rows = cameras[train_on][0], cameras[test_on][1]
        if not rows.any() or not test_rows.any():
            continue
        for name, width in (("mlp", hidden), ("linear", None)):
            predicted = classify(
                train_x[rows],
                stages.train[rows, 3],
                test_x[test_rows],
                hidden=width,
                epochs=epochs,
                seed=seed,
            )
            right = predicted == stages.test[test_rows, 3]
            correct, n = int(right.sum()), int(test_rows.sum())

            def counts(keys: np.ndarray, label: Any, right: np.ndarray = right) -> dict:
                return {
                    label(k): [int(right[keys == k].sum()), int((keys == k).sum())]
                    for k in np.unique(keys)
                }

            result[name][group] = {
                "accuracy": 100 * correct / n,
                "correct": correct,
                "n": n,
                "ci95": list(wilson_interval(correct, n)),
                "by_demo": counts(stages.test[test_rows, 0], str),
                "by_phase": counts(test_phases[test_rows], lambda k: names[k]),
                "by_camera": {
                    stages.cameras[c]: counts(stages.test[test_rows, 0][on], str, right[on])
                    for c in np.unique(stages.test[test_rows, 2])
                    for on in [stages.test[test_rows, 2] == c]
                },
            }
    return result


def demo_bootstrap(
    by_demo: Sequence[Mapping[str, Sequence[int]]], *, reps: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """The 95 % percentile interval (percent) of an accuracy pooled over runs whose test
    images come from the same few test demos: the demos are resampled with replacement (the
    same draw for every run), so images of one demo count as one draw, not many. ``by_demo``:
    per run, ``{demo: [correct, n]}``."""
    demos = sorted({d for run in by_demo for d in run})
    counts = np.array(
        [[sum(run.get(d, (0, 0))[k] for run in by_demo) for k in (0, 1)] for d in demos], float
    )
    rng = np.random.default_rng(seed)
    draws = rng.integers(len(demos), size=(reps, len(demos)))
    correct, n = counts[draws, 0].sum(1), counts[draws, 1].sum(1)
    rates = 100 * correct / np.maximum(n, 1)
    return (float(np.percentile(rates, 2.5)), float(np.percentile(rates, 97.5)))


def demo_proportion(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """An accuracy over seeds whose test images come from the same few test demos: the mean
    over seeds, with the bootstrap interval over test demos (:func:`demo_bootstrap`) widened
    to the t-interval over seeds; the Wilson interval, which takes every image as an
    independent draw, would be far too narrow."""
    rates = [100 * c["correct"] / c["n"] for c in cells]
    summary = mean_interval(rates, bounds=(0.0, 100.0))
    lo, hi = demo_bootstrap([c["by_demo"] for c in cells])
    if summary["ci95"] is not None:
        lo, hi = min(lo, summary["ci95"][0]), max(hi, summary["ci95"][1])
    summary["ci95"] = [lo, hi]
    summary["images"] = sum(c["n"] for c in cells)
    summary["demos"] = len({d for c in cells for d in c["by_demo"]})
    summary["by_phase"] = {
        phase: [sum(c["by_phase"].get(phase, (0, 0))[k] for c in cells) for k in (0, 1)]
        for phase in dict.fromkeys(p for c in cells for p in c["by_phase"])
    }
    return summary


def camera_proportion(cells: list[dict[str, Any]], camera: str) -> dict[str, Any] | None:
    """:func:`demo_proportion` of the test images of one ``camera`` in stage cells, or None
    where a cell has none."""
    per_camera = [c.get("by_camera", {}).get(camera) for c in cells]
    if not all(per_camera):
        return None
    return demo_proportion(
        [
            {
                "correct": sum(v[0] for v in by_demo.values()),
                "n": sum(v[1] for v in by_demo.values()),
                "by_demo": by_demo,
                "by_phase": {},
            }
            for by_demo in per_camera
        ]
    )


# ----------------------------------------------------------------------------------------------
# Pictures


def plot_alignment_curves(
    histories: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], path: pathlib.Path, title: str
) -> None:
    """Validation alignment error over epochs: one colour per method, one line per seed."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for k, (label, runs) in enumerate(histories.items()):
        for s, rows in enumerate(runs):
            ax.plot(
                [r["epoch"] for r in rows],
                [r["val_alignment_error"] for r in rows],
                color=f"C{k}",
                alpha=0.9,
                marker="o",
                ms=3,
                label=label if s == 0 else None,
            )
    save_curves(fig, ax, path, title=title, xlabel="epoch", ylabel="validation alignment error [%]")


def _project_2d(points: np.ndarray, method: str) -> np.ndarray:
    if method == "tsne":
        from sklearn.manifold import TSNE

        return TSNE(2, init="pca", random_state=0, perplexity=30).fit_transform(points)
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T


def plot_embedding_projection(
    embeddings: Mapping[str, Sequence[np.ndarray]],
    cameras: Sequence[str],
    path: pathlib.Path,
    method: str = "pca",
) -> None:
    """One panel per run: the embeddings of one test demo (``embeddings[run][camera]``, L x D)
    in 2-D, coloured by time, one marker per camera. Views that align fall on one curve."""
    plt = pyplot()
    markers = "os^Dv"
    columns = min(3, len(embeddings))
    rows = -(-len(embeddings) // columns)
    fig, axes = plt.subplots(
        rows,
        columns,
        figsize=(3.6 * columns + 1, 3.4 * rows),
        dpi=100,
        squeeze=False,
        layout="constrained",
    )
    for ax in axes.flat[len(embeddings) :]:
        ax.axis("off")
    for ax, (label, views) in zip(axes.flat, embeddings.items(), strict=False):
        stacked = np.concatenate(views)
        xy = _project_2d(stacked, method)
        offset = 0
        for c, view in enumerate(views):
            part = xy[offset : offset + len(view)]
            offset += len(view)
            sc = ax.scatter(
                part[:, 0],
                part[:, 1],
                c=np.linspace(0, 1, len(view)),
                cmap="viridis",
                marker=markers[c % len(markers)],
                s=10,
                label=cameras[c],
            )
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(fontsize=7, loc="best")
    fig.colorbar(sc, ax=axes.ravel().tolist(), label="time (fraction of the demo)")
    fig.suptitle(f"{method.upper()} of one test demo's embeddings", fontsize=10)
    fig.savefig(path)
    plt.close(fig)


def plot_nearest_neighbours(
    store: DemoStore,
    demo: int,
    query: tuple[str, np.ndarray],
    reference: tuple[str, np.ndarray],
    path: pathlib.Path,
    frames: int = 8,
) -> None:
    """Top row: evenly spaced frames of ``demo`` from the query camera; bottom row: the frame
    of the reference camera nearest in embedding space, with its step."""
    plt = pyplot()
    (query_cam, query_emb), (ref_cam, ref_emb) = query, reference
    nearest, _ = metrics.nearest_neighbours(query_emb, ref_emb)
    steps = np.linspace(0, len(query_emb) - 1, frames).astype(int)
    fig, axes = plt.subplots(2, frames, figsize=(1.6 * frames, 3.6), dpi=100)
    for k, step in enumerate(steps):
        match = int(nearest[step])
        for row, (camera, s) in enumerate(((query_cam, step), (ref_cam, match))):
            ax = axes[row][k]
            ax.imshow(store.read_frame(demo, int(s), camera))
            ax.set_title(
                f"{camera} {s}",
                fontsize=7,
                color="black"
                if row == 0
                else ("green" if abs(match - step) <= 0.05 * len(query_emb) else "red"),
            )
            ax.axis("off")
    fig.suptitle(
        "query frames (top) and their nearest neighbours from another camera (bottom)", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
