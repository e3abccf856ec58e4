"""The temporal evaluation suite (#20): ground-truth phases, each metric on a hand-computed
case, the TCC loss, and the suite end to end on generated and imported data."""

from __future__ import annotations

import json

import clfd
import numpy as np
import pytest
import torch
from clfd import metrics, suite
from clfd.cli import main as cli
from clfd.config import TrainConfig
from clfd.data import DemoStore
from clfd.embed import load_checkpoint
from clfd.methods import TCCSettings
from clfd.methods.tcc import tcc_loss
from clfd.train import train


def _curve(n: int, dim: int = 8, seed: int = 0) -> np.ndarray:
    """A sequence whose frames are all distinct and move steadily: a helix plus a ramp."""
    t = np.linspace(0, 1, n)
    cols = [np.cos(3 * t * (k + 1)) for k in range(dim - 1)] + [t]
    return np.stack(cols, 1).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Phases from the simulator


def test_every_demo_step_has_its_phase_and_the_phases_run_in_order(tiny_demos):
    store = DemoStore(tiny_demos)
    assert clfd.PHASES == (
        "approach", "descend", "close", "lift", "carry", "lower", "open", "retreat",
    )  # fmt: skip
    for position, info in enumerate(store.demos()):
        states = store.states(position)
        phase = states["phase"]
        assert phase.dtype == np.int8 and len(phase) == info["steps"]
        runs = phase[np.r_[True, phase[1:] != phase[:-1]]]
        assert runs.tolist() == list(range(8)), f"demo {info['index']}: runs {runs}"
        # The stage switch (the box 2 cm up) falls in the lift; the gripper is shut exactly
        # from close to lower.
        assert phase[info["stage_boundary"]] == clfd.PHASES.index("lift")
        closed = np.isin(phase[1:], [2, 3, 4, 5])
        assert ((states["gripper_command"][1:] < 0) == closed).all()


# ----------------------------------------------------------------------------------------------
# Each metric on a hand-computed case


def test_kendall_tau_is_1_against_itself_and_minus_1_against_its_reverse():
    a = _curve(40)
    assert metrics.kendall_tau(a, a) == 1.0
    assert metrics.kendall_tau(a, a[::-1]) == -1.0
    # Matches [0, 2, 1]: two concordant pairs, one discordant -> 1/3.
    ref = np.array([[0.0], [2.0], [1.0]], dtype=np.float32)
    assert metrics.kendall_tau(np.array([[0.0], [1.0], [2.0]]), ref) == pytest.approx(1 / 3)
    # Every frame matched to one frame: undefined.
    assert np.isnan(metrics.kendall_tau(a, a[:1]))
    taus = metrics.kendall_tau_pairs([a, a[::-1].copy(), a[:1]], [[0, 0], [0, 1], [1, 0], [0, 2]])
    assert taus[:3].tolist() == [1.0, -1.0, -1.0] and np.isnan(taus[3])
    with pytest.raises(clfd.InvalidInputError, match="names sequence 5"):
        metrics.kendall_tau_pairs([a], [[0, 5]])
    with pytest.raises(clfd.InvalidInputError, match="P x 2"):
        metrics.kendall_tau_pairs([a], [0, 0])
    with pytest.raises(clfd.InvalidInputError, match="negative"):
        metrics.kendall_tau_pairs([a], [[0, -1]])


def test_k_nearest_neighbours_match_a_brute_force_search():
    rng = np.random.default_rng(0)
    q, r = rng.normal(size=(37, 16)), rng.normal(size=(101, 16))
    index, distance = metrics.k_nearest_neighbours(q, r, 7)
    d = np.linalg.norm(q[:, None] - r[None], axis=-1)
    assert index.shape == (37, 7) and index.dtype == np.int64
    assert (index == np.argsort(d, axis=1, kind="stable")[:, :7]).all()
    np.testing.assert_allclose(distance, np.take_along_axis(d, index, 1), rtol=1e-5)
    nearest, _ = metrics.nearest_neighbours(q, r)
    assert (metrics.k_nearest_neighbours(q, r, 1)[0][:, 0] == nearest).all()
    assert metrics.k_nearest_neighbours(q, r[:3], 10)[0].shape == (37, 3)
    with pytest.raises(clfd.InvalidInputError, match="k"):
        metrics.k_nearest_neighbours(q, r, 0)


def test_phase_progress_and_event_targets_on_a_hand_computed_sequence():
    phases = np.array([0, 0, 0, 1, 1, 2])
    assert suite.phase_progress(phases).tolist() == [0, 0.5, 1, 0, 1, 0]
    # Phase 0 ends at t=2, phase 1 at t=4; L = 6.
    want = np.array([[t - 2, t - 4] for t in range(6)]) / 6
    np.testing.assert_allclose(suite.event_progress(phases, num_phases=3), want)
    with pytest.raises(clfd.InvalidInputError, match="never occurs"):
        suite.event_progress(np.array([0, 0, 2]), num_phases=3)


def test_progression_of_a_perfect_linear_embedding_has_r2_1_and_noise_does_not():
    rng = np.random.default_rng(1)
    phases = [np.repeat(np.arange(8), rng.integers(5, 30, size=8)) for _ in range(4)]
    progress = [suite.phase_progress(p) for p in phases]
    mix = rng.normal(size=(2, 6))

    def embed(y: np.ndarray) -> np.ndarray:  # an affine image of the progress, plus a constant
        return np.c_[y, np.ones_like(y)] @ mix + 0.5

    x = [embed(y) for y in progress]
    r2 = suite.phase_progression(
        np.concatenate(x[:3]), np.concatenate(progress[:3]), x[3], progress[3]
    )
    assert r2 == pytest.approx(1.0, abs=1e-9)
    noise = [rng.normal(size=(len(y), 6)) for y in progress]
    r2 = suite.phase_progression(
        np.concatenate(noise[:3]), np.concatenate(progress[:3]), noise[3], progress[3]
    )
    assert r2 < 0.2
    assert suite.r_squared(np.array([1.0, 2, 3]), np.array([1.0, 2, 3])) == 1.0
    assert suite.r_squared(np.array([1.0, 2, 3]), np.array([2.0, 2, 2])) == 0.0


def test_phase_retrieval_and_classification_on_hand_made_embeddings():
    gallery = np.array([[0.0], [0.1], [0.2], [10.0], [10.1]], dtype=np.float32)
    labels = np.array([0, 0, 1, 1, 1])
    query = np.array([[0.05], [10.05]], dtype=np.float32)
    # Query 0's 2 nearest: rows 0, 1 (label 0) -> 1.0; 3 nearest add row 2 (label 1) -> 2/3.
    # Query 1's nearest 3: rows 3, 4, 2 (all label 1) -> 1.0.
    got = suite.phase_retrieval(query, np.array([0, 1]), gallery, labels, ks=(2, 3))
    assert got == {"p@2": 1.0, "p@3": pytest.approx((2 / 3 + 1) / 2)}
    # Separable classes: every label fraction classifies the test rows perfectly.
    rng = np.random.default_rng(2)
    y = np.repeat(np.arange(8), 20)
    x = np.eye(8)[y] * 5 + rng.normal(scale=0.1, size=(160, 8))
    demo = np.tile(np.arange(10), 16)
    for fraction in (0.1, 0.5, 1.0):
        acc = suite.phase_classification(x, y, demo, x, y, fraction=fraction, seed=0, epochs=200)
        assert acc == 100.0, fraction


def test_sync_retrieval_finds_the_same_instant_in_other_cameras():
    a, b = _curve(50, seed=0), _curve(50, seed=1)
    views = [[a, a + 0.001], [b[::-1] + 3, b[::-1] + 3.001]]  # two demos, two cameras each
    assert suite.sync_retrieval(views, ks=(1,))["p@1"] == 1.0
    shuffled = [[a, a[np.random.default_rng(0).permutation(50)]], [b + 3, b + 3]]
    assert suite.sync_retrieval(shuffled, ks=(1,))["p@1"] < 0.8


# ----------------------------------------------------------------------------------------------
# TCC


def test_tcc_loss_is_lowest_for_aligned_sequences():
    torch.manual_seed(0)
    t = torch.linspace(0, 1, 16)
    u = torch.from_numpy(_curve(16) * 3)
    times = t.expand(3, 16)
    aligned = torch.stack([u, u + 0.01 * torch.randn_like(u), u + 0.01 * torch.randn_like(u)])
    unrelated = torch.stack([u, torch.randn_like(u), torch.randn_like(u)])
    collapsed = torch.stack([u, u.mean(0).expand_as(u), u.mean(0).expand_as(u)])
    losses = {
        name: tcc_loss(x, times).item()
        for name, x in (("aligned", aligned), ("unrelated", unrelated), ("collapsed", collapsed))
    }
    assert losses["aligned"] < losses["unrelated"] and losses["aligned"] < losses["collapsed"], (
        losses
    )
    # Gradients reach the embeddings and are finite, identical sequences included.
    x = aligned.clone().requires_grad_(True)
    tcc_loss(torch.cat([x, x[:1]]), torch.cat([times, times[:1]])).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="at least 2 sequences"):
        tcc_loss(aligned[:1], times[:1])
    with pytest.raises(ValueError, match="S x T"):
        tcc_loss(aligned, times[:, :3])


def test_tcc_trains_and_resumes_exactly(tiny_demos, tmp_path):
    def config(out, epochs):
        return TrainConfig(
            data=tiny_demos, out=str(out), method="tcc", cameras=["front", "top"], batch_size=16,
            epochs=epochs, lr=1e-3, frame_stride=2, tcc=TCCSettings(frames=8), progress=False,
        )  # fmt: skip

    straight = train(config(tmp_path / "straight", 2))
    train(config(tmp_path / "resumed", 1))
    resumed = train(config(tmp_path / "resumed", 2))
    a = torch.load(tmp_path / "straight/last.pt", weights_only=False)
    b = torch.load(tmp_path / "resumed/last.pt", weights_only=False)
    for key, value in a["encoder"].items():
        torch.testing.assert_close(b["encoder"][key], value, rtol=0, atol=0, msg=key)
    assert straight.history[-1]["val_alignment_error"] == resumed.history[-1]["val_alignment_error"]
    rows = straight.history
    assert all(np.isfinite(r["loss"]) and r["images_per_s"] > 0 for r in rows[1:])
    # 2 * 16 images per pair-method batch -> 4 sequences of 8 frames per TCC batch.
    assert a["config"]["tcc"]["frames"] == 8


# ----------------------------------------------------------------------------------------------
# The suite end to end


@pytest.fixture(scope="module")
def trained(tiny_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("suite") / "run"
    train(
        TrainConfig(
            data=tiny_demos, out=str(out), cameras=["front", "top"], batch_size=16, epochs=1,
            frame_stride=3, progress=False,
        )
    )  # fmt: skip
    return str(out / "best.pt")


def test_the_suite_reports_every_figure_on_simulated_demos(tiny_demos, trained, tmp_path):
    out = tmp_path / "suite.json"
    # No --seen: the cameras the encoder trained on (front, top); the first three of the store
    # were the default, which took the unseen wrist camera for a seen one.
    code = cli(["evaluate", "--checkpoint", trained, "--data", tiny_demos, "--suite",
                "--seeds", "0,1", "--out", str(out)])  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    run = result["suite"]["runs"][0]
    assert run["phases"] is True and run["unseen"] == ["wrist"]
    for fraction in ("0.1", "0.5", "1"):
        for group in ("seen", "unseen", "seen->unseen"):
            cell = run["classification"][fraction][group]
            assert 0 <= cell["mean"] <= 100 and cell["n"] == 2, (fraction, group, cell)
    for group in ("seen", "unseen", "seen->unseen"):
        assert set(run["progression"][group]) == {"within_phase", "to_events"}
    tau = run["kendall_tau"]
    assert tau["across_cameras"]["pairs"] == 6  # 1 test demo x 3 x 2 ordered camera pairs
    assert tau["across_demos"] == {}  # a single test demo has no pair
    assert set(run["retrieval"]["phase"]) == {"seen", "unseen"}
    assert 0 <= run["retrieval"]["sync"]["p@5"] <= 1
    lines = suite.report_section({"clfd": [run]})
    assert any(line.startswith("| clfd |") for line in lines)


def test_imported_video_has_no_phases_and_the_suite_says_so(tiny_demos, trained, tmp_path):
    """Imported video stands for any store without robot state: the suite runs Kendall's tau
    and synchronisation retrieval, and names what it skipped."""
    store = DemoStore(tiny_demos)
    positions = list(range(len(store.demos())))
    assert isinstance(suite.demo_phases(store, positions), list)
    encoder, config = load_checkpoint(trained)

    class NoState:  # the store as an importer writes it: images only
        def __init__(self, inner):
            self._inner = inner

        def __getattr__(self, name):
            return getattr(self._inner, name)

        def demos(self):
            return [{**d, "has_robot_state": False} for d in self._inner.demos()]

        def states(self, demo):
            raise clfd.InvalidInputError("images only")

    run = suite.run_suite(encoder, config, NoState(store), seen=["front", "top"], seeds=[0])
    assert run["phases"] is False
    assert "classification" not in run and "no phase labels" in run["skipped"][-1]
    assert run["kendall_tau"]["across_cameras"]["pairs"] == 6
    assert "sync" in run["retrieval"]
    with pytest.raises(clfd.InvalidInputError, match="not in the data set"):
        suite.run_suite(encoder, config, store, seen=["nowhere"])
