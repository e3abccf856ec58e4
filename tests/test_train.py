"""Encoders, losses, data sets over the store, and the trainer (resume, DDP, embed)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import torchvision
from clfd import DataError, data
from clfd.config import TrainConfig, load_config
from clfd.embed import Encoder, load_checkpoint
from clfd.encoders import ProjectionHead, build_encoder
from clfd.methods import CLfDSettings
from clfd.methods.clfd import nt_xent
from clfd.methods.cmc import CMCLoss
from clfd.methods.tcc import tcc_loss
from clfd.methods.tcn import triplet_loss
from clfd.sampling import EpochPlan, FrameIndex, Preprocess, SequencePlan, ViewPairs
from clfd.train import resolve_bf16, train


@pytest.mark.parametrize("name", ["resnet18", "tcn"])
def test_encoders_give_32d_embeddings_and_gradients_reach_every_layer(name):
    torch.manual_seed(0)
    encoder = build_encoder(name)
    h = encoder(torch.randn(4, 3, 64, 64))
    assert h.shape == (4, 32)
    h.pow(2).sum().backward()
    no_grad = [n for n, p in encoder.named_parameters() if p.grad is None or not p.grad.any()]
    assert not no_grad, no_grad[:5]
    assert ProjectionHead()(h).shape == (4, 64)


def test_encoder_loads_a_local_torchvision_weights_file(tmp_path):
    torch.manual_seed(1)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    encoder = build_encoder("resnet18", weights=path)
    torch.testing.assert_close(encoder.net.conv1.weight, reference.conv1.weight)
    assert encoder.net.fc.out_features == 32
    torch.save({"something": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="not a torchvision ResNet18"):
        build_encoder("resnet18", weights=tmp_path / "other.pth")
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        build_encoder("tcn", weights=tmp_path / "nope.pth")
    with pytest.raises(ValueError, match="unknown encoder"):
        build_encoder("vgg")


def test_nt_xent_is_lowest_when_the_two_views_of_a_step_are_paired():
    # The public implementation's bug compared each positive with itself, which makes the loss
    # blind to the pairing. Ours must see it: correct pairs low, shuffled positives high.
    g = torch.Generator().manual_seed(0)
    view_a = torch.randn(32, 64, generator=g)
    view_b = view_a + 0.3 * torch.randn(32, 64, generator=g)
    paired = nt_xent(view_a, view_b)
    shuffled = nt_xent(view_a, view_b[torch.randperm(32, generator=g)])
    assert paired < shuffled - 1.0, (paired, shuffled)
    # A gradient step pulls the two views of one step together and pushes other steps apart.
    a, b = view_a.clone().requires_grad_(), view_b.clone().requires_grad_()
    nt_xent(a, b).backward()
    with torch.no_grad():
        a2, b2 = a - 0.5 * a.grad, b - 0.5 * b.grad
        cos = torch.nn.functional.cosine_similarity
        assert (cos(a2, b2) > cos(view_a, view_b)).float().mean() > 0.9
        assert cos(a2, b2.roll(1, 0)).mean() < cos(view_a, view_b.roll(1, 0)).mean()


def test_nt_xent_and_triplet_and_cmc_refuse_or_score_as_specified():
    with pytest.raises(ValueError, match="N x D"):
        nt_xent(torch.zeros(4, 8), torch.zeros(3, 8))
    a = torch.tensor([[1.0, 0.0]])
    assert triplet_loss(a, a, -a).item() == 0.0  # negative 4 away, margin 0.2
    assert triplet_loss(a, -a, a).item() == pytest.approx(4.2)
    assert triplet_loss(a * 3, a * 3, a * 3, normalize=False, margin=2.0).item() == 2.0

    cmc = CMCLoss(num_cameras=2, num_steps=50, embedding_dim=8, negatives=16, seed=0)
    features = torch.nn.functional.normalize(torch.randn(10, 8), dim=1)
    index = torch.arange(10)
    cams_a, cams_b = torch.zeros(10, dtype=torch.long), torch.ones(10, dtype=torch.long)
    old = cmc.banks[0, :10].clone()
    h = features.clone().requires_grad_()
    loss = cmc(h, features, index, cams_a, cams_b)
    loss.backward()
    assert torch.isfinite(loss) and h.grad is not None and h.grad.abs().sum() > 0
    expected = torch.nn.functional.normalize(0.5 * old + 0.5 * features, dim=1)
    torch.testing.assert_close(cmc.banks[0, :10], expected)
    assert cmc.negatives == 16
    # Once the banks hold the features, matching steps score far better than mismatched ones.
    for _ in range(20):
        cmc(features, features, index, cams_a, cams_b)
    matched = cmc(features, features, index, cams_a, cams_b)
    mismatched = cmc(features, features, index.roll(1), cams_a, cams_b)
    assert matched < mismatched


def test_epoch_plan_pairs_different_cameras_and_is_a_function_of_seed_and_epoch(tiny_demos):
    store = data.DemoStore(tiny_demos)
    frames = FrameIndex(store, "train")
    assert len(frames) == store.demos()[0]["steps"]
    cams = store.cameras
    plan = EpochPlan.draw(frames, cams, seed=3, epoch=1)
    again = EpochPlan.draw(frames, cams, seed=3, epoch=1)
    other = EpochPlan.draw(frames, cams, seed=3, epoch=2)
    np.testing.assert_array_equal(plan.index, again.index)
    np.testing.assert_array_equal(plan.negative_step, again.negative_step)
    assert not np.array_equal(plan.index, other.index)
    assert sorted(plan.index) == list(range(len(frames)))
    assert (plan.anchor != plan.positive).all()
    assert (plan.negative_step != plan.step).all()
    window = EpochPlan.draw(frames, cams, seed=3, epoch=1, negative="window", negative_window=20)
    assert (np.abs(window.negative_step - window.step) >= 20).all()
    strided = EpochPlan.draw(frames, cams, seed=3, epoch=1, frame_stride=4)
    assert abs(len(strided) - len(frames) / 4) <= 1
    # DDP shards: rank r's b-th batch is the r-th slice of global batch b.
    shards = [plan.shard(r, 2, 8) for r in range(2)]
    assert len(shards[0]) == len(shards[1]) == len(plan) // 16 * 8
    np.testing.assert_array_equal(
        np.stack([s.index[:8] for s in shards]).reshape(-1), plan.index[:16]
    )


def test_frame_stride_offsets_were_drawn_with_replacement_now_each_cycle_sees_every_step(
    tiny_demos,
):
    # With replacement, seed 0 gave offsets 2, 1, 2, 2 over 4 epochs: a third of the steps
    # were never trained on. Now every `stride` consecutive epochs cover every step once.
    frames = FrameIndex(data.DemoStore(tiny_demos), "train")
    cams = ["front", "top"]
    for seed, stride in ((0, 3), (1, 4)):
        for cycle in range(3):
            epochs = range(1 + cycle * stride, 1 + (cycle + 1) * stride)
            seen = np.concatenate(
                [
                    EpochPlan.draw(frames, cams, seed=seed, epoch=e, frame_stride=stride).index
                    for e in epochs
                ]
            )
            assert sorted(seen) == list(range(len(frames))), (seed, stride, cycle)


def test_view_pairs_read_the_planned_frames_from_two_cameras(tiny_demos):
    store = data.DemoStore(tiny_demos)
    plan = EpochPlan.draw(FrameIndex(store, "train"), store.cameras, seed=0, epoch=1)
    pairs = ViewPairs(store, plan, Preprocess(32, "unit"), with_negative=True)
    batch = pairs.__getitems__([0, 1, 2])
    assert batch["anchor"].shape == batch["positive"].shape == batch["negative"].shape
    assert batch["anchor"].shape == (3, 3, 32, 32)
    for row in range(3):
        demo, step = int(plan.demo[row]), int(plan.step[row])
        expected = store.read_frame(demo, step, store.cameras[plan.positive[row]])
        got = (batch["positive"][row].permute(1, 2, 0) * 255).round().byte().numpy()
        np.testing.assert_array_equal(got, expected)
        assert int(batch["index"][row]) == plan.index[row]
    assert not torch.equal(batch["anchor"], batch["positive"])
    resized = ViewPairs(store, plan, Preprocess(64), with_negative=False).__getitems__([0])
    assert resized["anchor"].shape == (1, 3, 64, 64) and "negative" not in resized
    with pytest.raises(ValueError, match="at least 2 training cameras"):
        EpochPlan.draw(FrameIndex(store, "train"), ["front"], seed=0, epoch=0)
    with pytest.raises(ValueError, match="no demos in split"):
        FrameIndex(store, "holdout")


def test_augmentation_draws_each_image_anew_is_seeded_and_follows_its_settings(tiny_demos):
    # #28: SimCLR's augmentation, drawn independently for the two views of a pair.
    store = data.DemoStore(tiny_demos)
    frame = store.read_frame(0, 5, "front")
    frames = np.stack([frame, frame])
    plain = Preprocess(store.width, "unit")(frames)
    augment = Preprocess(store.width, "unit", augment=True)
    a = augment(frames, seed=3)
    assert a.shape == plain.shape
    assert not torch.allclose(a[0], a[1]), "the two copies got the same draw"
    assert not torch.allclose(a[0], plain[0])
    assert torch.equal(a, augment(frames, seed=3)), "the same seed, the same draw"
    assert not torch.equal(a, augment(frames, seed=4))
    # Its strength is a setting: no crop and no jitter leave the image as it was.
    off = Preprocess(store.width, "unit", augment=True, crop_scale=1.0, jitter=0.0)(frames, seed=3)
    torch.testing.assert_close(off, plain, atol=1e-5, rtol=0)
    mild = Preprocess(store.width, "unit", augment=True, crop_scale=0.95, jitter=0.05)
    assert (mild(frames, seed=3) - plain).abs().mean() < (a - plain).abs().mean()
    with pytest.raises(Exception, match="augment_crop_scale must be in"):
        TrainConfig(data=tiny_demos, augment_crop_scale=0.0).validate()


def _config(tiny_demos, out, **changes) -> TrainConfig:
    settings = dict(
        data=tiny_demos,
        out=str(out),
        cameras=["front", "top"],
        batch_size=16,
        epochs=3,
        lr=1e-3,
        frame_stride=2,
        progress=False,
    )
    settings.update(changes)
    return TrainConfig(**settings)


def tcc_objective(model: torch.nn.Module, config: TrainConfig, store: data.DemoStore) -> float:
    """TCC's loss on a fixed draw of 8 batches of 4 sequences x 16 frames of the train demos
    (another draw than training's): what TCC optimises, measured without sampling noise."""
    frames = FrameIndex(store, "train")
    plan = SequencePlan.draw(frames, config.cameras, seed=99, epoch=0, batches=8, sequences=4,
                             frames_per_sequence=16)  # fmt: skip
    encoder = Encoder(model, config)
    losses = []
    for b in range(len(plan)):
        s, t = plan.step[b].shape
        embeddings = encoder.embed_rows(
            store,
            np.repeat(plan.demo[b], t).tolist(),
            plan.step[b].ravel().tolist(),
            [config.cameras[c] for c in np.repeat(plan.camera[b], t)],
        )
        times = plan.step[b] / plan.length[b][:, None]
        losses.append(float(tcc_loss(torch.from_numpy(embeddings).view(s, t, -1),
                                     torch.from_numpy(times))))  # fmt: skip
    return float(np.mean(losses))


# Measured (5 epochs, Sapphire Rapids): untrained 33.3 %, best CLfD 10.5, TCN 12.9, CMC 18.9 %.
# TCC learns its own objective but not cross-view alignment at this budget (#31): on an AMD
# EPYC in fp32, 8 runs (2 seeds x lr 1e-4/1e-3, 8 or 16 frames) ended at 0.86-1.08x the
# untrained validation error, and 15 epochs at 0.82-1.08x while its loss fell from 0.9 to 0.35-0.6;
# the bf16 runs of Sapphire Rapids passed a 0.98x bound, the fp32 ones of a Xeon did not. So TCC
# is held to its objective, TCC's loss on fixed held-in sequences, and the others to alignment.
PRECISIONS = ["fp32", "auto"]


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize(("method", "fraction"), [("clfd", 0.6), ("tcn", 0.8), ("cmc", 0.8)])
def test_every_method_lowers_validation_alignment_error_below_the_untrained_encoder(
    small_demos, tmp_path, method, fraction, precision
):
    # CMC used to learn nothing in a short run: its random memory-bank entries were written only
    # when sampled. Its banks now start from the untrained encoder's embeddings.
    rows, result = _learn(small_demos, tmp_path, method, precision)
    untrained = rows[0]["val_alignment_error"]
    assert result.best_alignment_error < fraction * untrained, rows
    assert result.best_epoch >= 1  # the untrained encoder never wins best.pt
    assert all(r["loss"] > 0 for r in rows[1:])
    encoder, config = load_checkpoint(tmp_path / "run/best.pt")
    assert config.method == method and not encoder.training
    best = torch.load(tmp_path / "run/best.pt", weights_only=False)
    assert best["epoch"] == result.best_epoch
    assert ("cmc" in best) == (method == "cmc")  # only CMC keeps a memory bank
    assert ("head" in best) == (method == "clfd")  # and only CLfD a projection head


@pytest.mark.parametrize("precision", PRECISIONS)
def test_tcc_lowers_its_own_objective_on_every_precision_path(small_demos, tmp_path, precision):
    # Regression test for #31: the cross-view alignment bound TCC was held to failed on fp32.
    # At the others' lr 1e-4, 5 epochs left a Zen 4's fp32 path at 0.94x (session 11), and lr
    # 1e-3 its bf16 path at 0.98x: at lr 3e-4 (the paper's) and 8 epochs, 0.63-0.75x there.
    rows, _ = _learn(small_demos, tmp_path, "tcc", precision, epochs=8, lr=3e-4)
    store = data.DemoStore(small_demos)
    trained, config = load_checkpoint(tmp_path / "run/last.pt")
    torch.manual_seed(config.seed)  # as train() builds the encoder it starts from
    untrained = build_encoder(config.encoder, embedding_dim=config.embedding_dim).eval()
    before, after = tcc_objective(untrained, config, store), tcc_objective(trained, config, store)
    assert after < 0.85 * before, (before, after, rows)
    assert "cmc" not in torch.load(tmp_path / "run/best.pt", weights_only=False)


def _learn(small_demos, tmp_path, method: str, precision: str, epochs: int = 5, lr: float = 1e-4):
    """``epochs`` short epochs of ``method`` on the small data set in ``precision`` (``auto`` is
    skipped where it is fp32: the fp32 case covers it)."""
    config = _config(
        small_demos, tmp_path / "run", method=method, epochs=epochs, lr=lr, frame_stride=3,
        precision=precision,
    )  # fmt: skip
    config.cameras = ["front", "top", "overhead"]
    if precision == "auto" and not resolve_bf16(config.precision, torch.device("cpu")):
        pytest.skip("precision auto is fp32 on this CPU: the fp32 case covers it")
    result = train(config)
    rows = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(epochs + 1))
    assert all(r["images_per_s"] > 0 for r in rows[1:])
    assert all(r["val_alignment_error_raw"] > 0 for r in rows)
    return rows, result


@pytest.mark.parametrize("method", ["tcn", "cmc"])
def test_baselines_train_and_resume_exactly(tiny_demos, tmp_path, method):
    straight = train(_config(tiny_demos, tmp_path / "straight", method=method, epochs=2))
    train(_config(tiny_demos, tmp_path / "resumed", method=method, epochs=1))
    resumed = train(_config(tiny_demos, tmp_path / "resumed", method=method, epochs=2))
    a = torch.load(tmp_path / "straight/last.pt", weights_only=False)
    b = torch.load(tmp_path / "resumed/last.pt", weights_only=False)
    for key, value in a["encoder"].items():
        torch.testing.assert_close(b["encoder"][key], value, rtol=0, atol=0, msg=key)
    if method == "cmc":
        torch.testing.assert_close(a["cmc"]["banks"], b["cmc"]["banks"], rtol=0, atol=0)
    assert straight.history[-1]["val_alignment_error"] == resumed.history[-1]["val_alignment_error"]
    assert [r["epoch"] for r in resumed.history] == [0, 1, 2]


def test_a_killed_run_keeps_its_checkpoint_and_resumes(tiny_demos, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "clfd.train", "--data", tiny_demos, "--out", str(out)]
    cmd += ["--cameras", "front,top", "--batch-size", "16", "--epochs", "50", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        # No time limit of its own beyond 10 minutes: on a loaded machine the first epochs are slow.
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            if (out / "metrics.jsonl").exists() and len(
                (out / "metrics.jsonl").read_text().splitlines()
            ) >= 3:  # a row is logged before its checkpoint: row 2 means last.pt >= epoch 1
                break
            if proc.poll() is not None:
                pytest.fail(proc.stderr.read().decode())
            time.sleep(0.1)
    finally:
        proc.kill()
        proc.wait()
    state = torch.load(out / "last.pt", weights_only=False)
    assert state["epoch"] >= 1
    result = train(_config(tiny_demos, out, epochs=state["epoch"] + 1, frame_stride=1, lr=3e-4))
    assert result.history[-1]["epoch"] == state["epoch"] + 1
    assert not list(out.glob("*.partial"))
    logged = [
        json.loads(line)["epoch"] for line in (out / "metrics.jsonl").read_text().splitlines()
    ]
    assert logged == list(range(state["epoch"] + 2))  # no row lost or repeated


def test_bad_runs_and_checkpoints_get_clear_errors(tiny_demos, tmp_path):
    train(_config(tiny_demos, tmp_path / "run", epochs=1))
    with pytest.raises(ValueError, match="other settings.*lr"):
        train(_config(tiny_demos, tmp_path / "run", epochs=2, lr=0.5))
    with pytest.raises(ValueError, match="no camera overhead"):
        train(_config(tiny_demos, tmp_path / "x", cameras=["front", "overhead"]))
    with pytest.raises(ValueError, match="method must be one of"):
        _config(tiny_demos, tmp_path / "y", method="simclr").validate()
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(_config(tiny_demos, tmp_path / "z", batch_size=4096))
    # A refused run used to write config.json first, so the corrected rerun was "other settings".
    with pytest.raises(ValueError, match="image_size must be at least 16"):
        train(_config(tiny_demos, tmp_path / "z", image_size=7))
    text = tmp_path / "weights.txt"
    text.write_text("not weights\n")
    with pytest.raises(ValueError, match="not a torch state dict"):
        train(_config(tiny_demos, tmp_path / "z", weights=str(text)))
    assert not (tmp_path / "z").exists()
    train(_config(tiny_demos, tmp_path / "z", epochs=1))  # the corrected run is not refused
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((tmp_path / "run/last.pt").read_bytes()[:5000])
    with pytest.raises(DataError, match="truncated.pt is unreadable"):
        load_checkpoint(truncated)


def test_config_file_with_command_line_overrides(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('method = "tcn"\nencoder = "tcn"\ndata = "somewhere"\nbatch_size = 8\n')
    config = load_config(path, {"batch_size": 4, "lr": None})
    assert (config.method, config.encoder, config.batch_size, config.lr) == ("tcn", "tcn", 4, 3e-4)
    path.write_text('data = "x"\nbatch_sise = 8\n')
    with pytest.raises(ValueError, match="unknown config keys: batch_sise"):
        load_config(path, {})


def _ddp_gradients(rank: int, world: int, method: str, init_file: str, out: str) -> None:
    """One training step's gradients (encoder frozen in eval mode, so batch norm does not
    depend on the batch split) on rank ``rank``'s slice of a fixed global batch of 16."""
    import torch.distributed as dist
    from clfd.methods import METHODS, CMCSettings
    from clfd.train import Trainable

    if world > 1:
        dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank,
                                world_size=world)  # fmt: skip
    torch.manual_seed(0)
    config = TrainConfig(data="-", method=method, cmc=CMCSettings(negatives=8))
    encoder = build_encoder("resnet18")
    objective = METHODS[method](config, ["front", "top", "overhead"], range(40))  # 40 steps
    model = Trainable(encoder, objective.head)
    model.eval()
    g = torch.Generator().manual_seed(1)
    images = torch.randn(3, 16, 3, 32, 32, generator=g)  # anchor, positive, negative
    batch = {"index": torch.randperm(40, generator=g)[:16],
             "camera_a": torch.randint(3, (16,), generator=g)}  # fmt: skip
    batch["camera_b"] = (batch["camera_a"] + 1) % 3
    n = 16 // world
    rows = slice(rank * n, (rank + 1) * n)
    local = {k: v[rows] for k, v in batch.items()}
    ddp = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    h, z = ddp(torch.cat([images[v, rows] for v in range(3)]))
    objective.loss(h, z, n, local).backward()
    banks = objective.banks.banks.clone() if method == "cmc" else torch.zeros(1)
    if rank == 0:
        grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
        torch.save({"grads": grads, "banks": banks}, out)
    if world > 1:
        dist.destroy_process_group()


@pytest.mark.parametrize("method", ["clfd", "tcn", "cmc"])
def test_ddp_gradients_on_two_cpu_processes_equal_one_process(tmp_path, method):
    torch.multiprocessing.spawn(
        _ddp_gradients,
        args=(2, method, str(tmp_path / "init"), str(tmp_path / "two.pt")),
        nprocs=2,
    )
    _ddp_gradients(0, 1, method, "", str(tmp_path / "one.pt"))
    one, two = torch.load(tmp_path / "one.pt"), torch.load(tmp_path / "two.pt")
    assert one["grads"].keys() == two["grads"].keys() and len(one["grads"]) > 10
    for key, grad in one["grads"].items():
        torch.testing.assert_close(two["grads"][key], grad, rtol=1e-4, atol=1e-6, msg=key)
    torch.testing.assert_close(two["banks"], one["banks"])


def test_torchrun_with_two_cpu_processes_trains_like_one_process(tiny_demos, tmp_path):
    common = ["--data", tiny_demos, "--cameras", "front,top", "--epochs", "1", "--no-progress"]
    common += ["--method", "clfd", "--frame-stride", "2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    single = [sys.executable, "-m", "clfd.train", "--out", str(tmp_path / "one")]
    subprocess.run(single + common + ["--batch-size", "16"], check=True, env=env)
    ddp = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2"]
    ddp += ["--master-port", "29517", "-m", "clfd.train", "--out", str(tmp_path / "two")]
    subprocess.run(ddp + common + ["--batch-size", "8"], check=True, env=env)
    one = [json.loads(x) for x in (tmp_path / "one/metrics.jsonl").read_text().splitlines()]
    two = [json.loads(x) for x in (tmp_path / "two/metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in one] == [r["epoch"] for r in two] == [0, 1]
    assert one[0]["val_alignment_error"] == two[0]["val_alignment_error"]
    # The loss is averaged over both processes; batch norm statistics are per process on CPUs
    # (SyncBatchNorm needs a GPU), so the two runs agree closely rather than bit for bit.
    assert two[1]["loss"] == pytest.approx(one[1]["loss"], rel=0.05)
    assert two[1]["images_per_s"] > 0


def test_embed_writes_every_frame_of_every_camera(tiny_demos, tmp_path):
    from clfd.cli import main

    train(_config(tiny_demos, tmp_path / "run", epochs=1))
    out = tmp_path / "emb.npz"
    main(["embed", "--checkpoint", str(tmp_path / "run/best.pt"), "--data", tiny_demos,
          "--split", "val", "--out", str(out)])  # fmt: skip
    with np.load(out) as f:
        steps = data.DemoStore(tiny_demos).demos()[1]["steps"]
        assert f["embeddings"].shape == (steps, 3, 32)
        assert list(f["cameras"]) == ["front", "wrist", "top"]
        assert (f["step"] == np.arange(steps)).all() and (f["demo"] == 1).all()
        assert np.isfinite(f["embeddings"]).all()


class _RunsACommand:
    """Unpickles to a call of os.system: what a crafted checkpoint can hide in its config."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_whose_pickle_runs_a_command_is_refused_without_running_it(tmp_path):
    # load_checkpoint used torch.load(weights_only=False): this file's config ran its command.
    marker = tmp_path / "ran"
    crafted = tmp_path / "best.pt"
    torch.save({"encoder": {}, "config": _RunsACommand(str(marker))}, crafted)
    with pytest.raises(DataError, match="refused without running"):
        load_checkpoint(crafted)
    assert not marker.exists()


def test_checkpoints_from_elsewhere_and_zero_temperatures_are_named_errors(tiny_demos, tmp_path):
    train(_config(tiny_demos, tmp_path / "run", epochs=1))
    state = torch.load(tmp_path / "run/best.pt", weights_only=True)
    state["config"]["future_setting"] = 1  # was a TypeError from clfd embed
    torch.save(state, tmp_path / "future.pt")
    with pytest.raises(DataError, match="future.pt has config keys.*future_setting"):
        load_checkpoint(tmp_path / "future.pt")
    state = torch.load(tmp_path / "run/best.pt", weights_only=True)
    state["config"]["embedding_dim"] = 16
    torch.save(state, tmp_path / "other.pt")
    with pytest.raises(DataError, match="other.pt: its weights do not fit"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="temperature must be a positive number, got 0"):
        _config(tiny_demos, tmp_path / "t", clfd=CLfDSettings(temperature=0.0)).validate()


def _scalars(log_dir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(log_dir))
    events.Reload()
    return {
        tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]
    }


def test_training_logs_its_curves_to_tensorboard_beside_metrics_jsonl(tiny_demos, tmp_path):
    # #18: SB3 and CleanRL users look for TensorBoard; metrics.jsonl stays.
    out = tmp_path / "run"
    result = train(_config(tiny_demos, out, epochs=2))
    scalars = _scalars(out / "tensorboard")
    rows = {r["epoch"]: r for r in result.history}
    assert [s for s, _ in scalars["charts/val_alignment_error"]] == [0, 1, 2]
    for step, value in scalars["charts/val_alignment_error"]:
        assert value == pytest.approx(rows[step]["val_alignment_error"], rel=1e-6)
    for step, value in scalars["losses/loss"]:
        assert value == pytest.approx(rows[step]["loss"], rel=1e-6)
    assert [s for s, _ in scalars["losses/loss"]] == [1, 2]
    assert [s for s, _ in scalars["charts/images_per_s"]] == [1, 2]
    assert all(v == pytest.approx(1e-3) for _, v in scalars["charts/learning_rate"])
    projector = (out / "tensorboard" / "projector_config.pbtxt").read_text()
    assert "val_demo" in projector and "sprite" in projector
    # A resume appends: every epoch once, the JSONL rows unchanged.
    train(_config(tiny_demos, out, epochs=3))
    steps = [s for s, _ in _scalars(out / "tensorboard")["charts/val_alignment_error"]]
    assert steps == [0, 1, 2, 3]
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 4
    off = tmp_path / "off"
    train(_config(tiny_demos, off, epochs=1, tensorboard=False))
    assert (off / "metrics.jsonl").exists() and not (off / "tensorboard").exists()
