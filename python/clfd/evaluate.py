"""Evaluation of trained encoders: test-split alignment error, stage classification on frozen
embeddings (the paper's Table 2), and the pictures of the report.

    >>> encoder, config = load_checkpoint("runs/clfd-resnet18-s0/best.pt")
    >>> split_alignment_error(encoder, config, store, ["front", "top", "overhead"])
    >>> stages = StageSet.draw(store, images=4000, test_images=200, seed=0)
    >>> stage_classification(encoder, config, store, stages, seen=["front", "top", "overhead"])
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from clfd import metrics
from clfd.data import DemoStore
from clfd.datasets import FrameIndex, Preprocess
from clfd.plots import pyplot, save_curves
from clfd.train import TrainConfig, embed_frames

__all__ = [
    "StageSet",
    "plot_alignment_curves",
    "plot_embedding_projection",
    "plot_nearest_neighbours",
    "preprocess_for",
    "stage_classification",
    "split_alignment_error",
]


def preprocess_for(config: TrainConfig, store: DemoStore) -> Preprocess:
    """The evaluation preprocessing of a trained encoder (its input size, no augmentation)."""
    return Preprocess(config.image_size or store.width, config.normalization)


def split_alignment_error(
    encoder: nn.Module,
    config: TrainConfig,
    store: DemoStore,
    cameras: Sequence[str],
    split: str = "test",
) -> float:
    """Alignment error (percent) over every ordered pair of ``cameras`` of every demo of
    ``split``."""
    demos = FrameIndex(store, split).demos
    embeddings = embed_frames(encoder, store, preprocess_for(config, store), demos, cameras)
    return float(metrics.alignment_error_set(embeddings))


@dataclass(frozen=True)
class StageSet:
    """The pick/place classification set: ``(demo, step, camera, label)`` rows, balanced over
    the two stages and every camera; training rows from the train and val demos, test rows
    from the test demos, so no test image shares a demo with a training image."""

    cameras: tuple[str, ...]
    train: np.ndarray  # N x 4 int64: demo position, step, camera index, label (0 pick, 1 place)
    test: np.ndarray

    @staticmethod
    def draw(store: DemoStore, *, images: int, test_images: int, seed: int = 0) -> StageSet:
        """``images`` rows in all (``test_images`` of them test rows), split evenly over 2
        stages x the store's cameras.

        Raises:
            ValueError: a demo without robot state (imported video has no stage labels), or
                fewer frames of a stage than asked for.
        """
        cameras = tuple(store.cameras)
        groups = 2 * len(cameras)
        if test_images < groups or images - test_images < groups:
            raise ValueError(
                f"need at least {groups} training and {groups} test images (2 stages x "
                f"{len(cameras)} cameras), got {images - test_images} and {test_images}"
            )
        rng = np.random.default_rng(seed)
        infos = store.demos()
        no_state = [d["index"] for d in infos if not d["has_robot_state"]]
        if no_state:
            raise ValueError(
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
                raise ValueError(f"{store.path}: no {'/'.join(splits)} demos for stage rows")
            pools[part] = np.concatenate(rows)
        chosen = {}
        for part, total in (("train", images - test_images), ("test", test_images)):
            pool, out = pools[part], []
            for k in range(groups):
                label, camera = k % 2, k // 2
                n = total // groups + (1 if k < total % groups else 0)
                candidates = pool[pool[:, 2] == label]
                if len(candidates) == 0:
                    raise ValueError(f"{store.path}: no {part} frames of stage {label}")
                pick = rng.choice(len(candidates), n, replace=n > len(candidates))
                rows = candidates[pick]
                out.append(np.stack([rows[:, 0], rows[:, 1], np.full(n, camera), rows[:, 2]], 1))
            chosen[part] = rng.permutation(np.concatenate(out))
        return StageSet(cameras, chosen["train"], chosen["test"])


def _embed_rows(
    encoder: nn.Module,
    preprocess: Preprocess,
    store: DemoStore,
    rows: np.ndarray,
    cameras: Sequence[str],
    batch_size: int = 128,
) -> np.ndarray:
    device = next(encoder.parameters()).device
    out = []
    with torch.inference_mode():
        for start in range(0, len(rows), batch_size):
            part = rows[start : start + batch_size]
            frames = store.read_batch(
                part[:, 0].tolist(), part[:, 1].tolist(), [cameras[c] for c in part[:, 2]]
            )
            out.append(encoder(preprocess(frames).to(device)).float().cpu().numpy())
    return np.concatenate(out)


def _fit_classifier(
    features: np.ndarray, labels: np.ndarray, *, hidden: int | None, epochs: int, seed: int
) -> nn.Module:
    torch.manual_seed(seed)
    dim = features.shape[1]
    model: nn.Module = (
        nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 2))
        if hidden
        else nn.Linear(dim, 2)
    )
    x, y = torch.from_numpy(features), torch.from_numpy(labels)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2 if hidden is None else 3e-3)
    for _ in range(epochs):  # full batch: a few thousand 32-d rows
        optimizer.zero_grad()
        nn.functional.cross_entropy(model(x), y).backward()
        optimizer.step()
    return model.eval()


def stage_classification(
    encoder: nn.Module,
    config: TrainConfig,
    store: DemoStore,
    stages: StageSet,
    *,
    seen: Sequence[str],
    epochs: int = 500,
    hidden: int = 64,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Accuracy (percent) of an MLP with two fully connected layers and of a linear probe,
    trained on frozen embeddings of the training rows (every camera), on the test rows of the
    ``seen`` cameras, of all cameras and of the other (unseen) cameras."""
    unknown = sorted(set(seen) - set(stages.cameras))
    if unknown:
        raise ValueError(f"seen cameras {unknown} are not in the data set {stages.cameras}")
    preprocess = preprocess_for(config, store)
    train_x = _embed_rows(encoder, preprocess, store, stages.train, stages.cameras)
    test_x = _embed_rows(encoder, preprocess, store, stages.test, stages.cameras)
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    train_x, test_x = (train_x - mean) / std, (test_x - mean) / std
    seen_idx = [stages.cameras.index(c) for c in seen]
    is_seen = np.isin(stages.test[:, 2], seen_idx)
    groups = {"seen": is_seen, "seen+unseen": np.ones_like(is_seen), "unseen": ~is_seen}
    result = {}
    for name, width in (("mlp", hidden), ("linear", None)):
        model = _fit_classifier(
            train_x.astype(np.float32), stages.train[:, 3], hidden=width, epochs=epochs, seed=seed
        )
        with torch.no_grad():
            predicted = model(torch.from_numpy(test_x.astype(np.float32))).argmax(1).numpy()
        correct = predicted == stages.test[:, 3]
        result[name] = {
            g: float(100 * correct[mask].mean()) if mask.any() else float("nan")
            for g, mask in groups.items()
        }
    return result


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
