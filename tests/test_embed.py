"""Inference apart from training (#17): one :class:`clfd.embed.Encoder` turns frames into
embeddings for validation, evaluation, the environment and `clfd embed`; a run's
config.json records the values it resolved."""

import json
import logging

import clfd
import numpy as np
import pytest
import torch
from clfd import data
from clfd.config import TrainConfig
from clfd.embed import Encoder, load_checkpoint
from clfd.evaluate import alignment_error, split_alignment_error
from clfd.train import train


@pytest.fixture(scope="module")
def run(tiny_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("embed") / "run"
    train(
        TrainConfig(
            data=tiny_demos, out=str(out), cameras=["front", "top"], batch_size=16, epochs=1,
            frame_stride=3, precision="fp32", progress=False, tensorboard=False,
        )
    )  # fmt: skip
    return out


@pytest.fixture
def logs(caplog, monkeypatch):
    """caplog, also after `clfd`'s command line stopped its logger propagating (cli.main)."""
    monkeypatch.setattr(logging.getLogger("clfd"), "propagate", True)
    return caplog


def test_config_json_records_the_cameras_and_image_size_the_run_used(tiny_demos, run):
    # config.json said cameras [] (all) and image_size 0 (the data's): an encoder did not know
    # what it was trained on.
    saved = json.loads((run / "config.json").read_text())
    assert saved["cameras"] == ["front", "top"] and saved["eval_cameras"] == ["front", "top"]
    assert saved["image_size"] == 32 and saved["data_resolution"] == 32
    assert Encoder.load(run / "best.pt").config == TrainConfig(**saved)


def test_validation_and_evaluation_embed_through_the_same_encoder(tiny_demos, run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    best = min(rows[1:], key=lambda r: r["val_alignment_error"])
    store = data.DemoStore(tiny_demos)
    encoder = Encoder.load(run / "best.pt")
    error = alignment_error(encoder, store, ["front", "top"], "val")
    assert error["normalised"] == best["val_alignment_error"]
    assert error["raw"] == best["val_alignment_error_raw"]
    model, config = load_checkpoint(run / "best.pt")
    assert split_alignment_error(model, config, store, ["front", "top"], "val") == error


def test_the_encoder_batches_like_one_call_and_puts_a_training_network_back(tiny_demos, run):
    store = data.DemoStore(tiny_demos)
    encoder = Encoder.load(run / "best.pt")
    frames = store.read_batch([0, 1, 2], [0, 3, 6], ["front", "top", "wrist"])
    once = encoder(frames)
    assert once.shape == (3, 32) and once.dtype == np.float32
    encoder.batch_size = 2
    rows = encoder.embed_rows(store, [0, 1, 2], [0, 3, 6], ["front", "top", "wrist"])
    np.testing.assert_allclose(rows, once, rtol=1e-5, atol=1e-5)
    encoder.model.train()
    np.testing.assert_allclose(encoder(frames), once, rtol=1e-5, atol=1e-5)  # eval mode inside
    assert encoder.model.training
    per_demo = encoder.embed_demos(store, [1], ["top"])
    steps = store.demos()[1]["steps"]
    assert len(per_demo) == 1 and per_demo[0][0].shape == (steps, 32)
    np.testing.assert_allclose(per_demo[0][0][3], once[1], rtol=1e-5, atol=1e-5)


def test_embeddings_own_their_memory_and_keep_no_torch_tensor_alive(run):
    # They were numpy views of the network's output tensor. An RL run keeps one per demo
    # transition (13k in the bench), and the small tensors kept alive pinned the allocator's
    # freed memory around them: 13 GB resident after the demo episodes, 1.2 GB with a copy.
    encoder = Encoder.load(run / "best.pt")
    for optimize in (False, True):
        encoder.optimize = optimize
        embeddings = encoder(np.zeros((2, 32, 32, 3), np.uint8))
        assert embeddings.flags.owndata and embeddings.base is None


def test_the_encoder_warns_on_frames_of_another_size_and_refuses_what_are_not_frames(run, logs):
    encoder = Encoder.load(run / "best.pt")
    encoder(np.zeros((2, 32, 32, 3), np.uint8))  # its own data's size: no warning
    assert not logs.records
    assert encoder(np.zeros((1, 64, 64, 3), np.uint8)).shape == (1, 32)
    encoder(np.zeros((1, 64, 64, 3), np.uint8))
    assert [r.levelname for r in logs.records] == ["WARNING"]  # once per size
    assert "trained on 32 px frames and is given 64 px ones" in logs.text
    with pytest.raises(clfd.InvalidInputError, match="uint8 N x H x W x 3"):
        encoder(np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(clfd.InvalidInputError, match="uint8 N x H x W x 3"):
        encoder(np.zeros((1, 32, 32, 3), np.float32))


def test_runs_and_checkpoints_from_before_resolved_configs_still_resume_and_load(
    tiny_demos, run, tmp_path, logs
):
    # An older clfd wrote cameras [] / eval_cameras [] / image_size 0 and no data_resolution.
    old = tmp_path / "old"
    old.mkdir()
    config = json.loads((run / "config.json").read_text())
    config.update(cameras=[], eval_cameras=[], image_size=0)
    del config["data_resolution"]
    (old / "config.json").write_text(json.dumps(config))
    (old / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text())
    for name in ("best.pt", "last.pt"):
        state = torch.load(run / name, weights_only=True)
        state["config"] = config
        torch.save(state, old / name)
    encoder = Encoder.load(old / "best.pt")
    assert encoder.config.image_size == 0 and encoder.config.data_resolution == 0
    old_embeddings = encoder(np.zeros((1, 32, 32, 3), np.uint8))
    assert not logs.records  # nothing recorded, nothing to warn about
    np.testing.assert_array_equal(
        old_embeddings, Encoder.load(run / "best.pt")(np.zeros((1, 32, 32, 3), np.uint8))
    )
    # Resuming it with all cameras is the same run; config.json then records the resolved values.
    resumed = train(
        TrainConfig(
            data=tiny_demos, out=str(old), batch_size=16, epochs=2, frame_stride=3,
            precision="fp32", progress=False, tensorboard=False,
        )
    )  # fmt: skip
    assert [r["epoch"] for r in resumed.history] == [0, 1, 2]
    assert json.loads((old / "config.json").read_text())["cameras"] == ["front", "wrist", "top"]


def test_runs_and_checkpoints_with_the_flat_settings_of_before_17_still_resume_and_load(
    tiny_demos, run, tmp_path
):
    # Before #17 config.json held every method's settings, flat (cmc_negatives, tcc_frames),
    # and checkpoints None for the parts a method does not have.
    from clfd.config import TrainConfig, flat_settings

    record = json.loads((run / "config.json").read_text())
    assert "cmc" not in record and "tcn" not in record  # a CLfD run records CLfD's only
    flat = {k: v for k, v in record.items() if k != "clfd"}
    for name, (method, setting) in flat_settings().items():
        flat[name] = getattr(TrainConfig(), method).__dict__[setting]
    flat.update(record["clfd"])
    assert "cmc_negatives" in flat and "triplet_normalize" in flat and "temperature" in flat
    old = tmp_path / "old"
    old.mkdir()
    (old / "config.json").write_text(json.dumps(flat))
    (old / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text())
    for name in ("best.pt", "last.pt"):
        state = torch.load(run / name, weights_only=True)
        state.update(config=flat, cmc=None, cmc_sampler=None)
        torch.save(state, old / name)
    model, config = load_checkpoint(old / "best.pt")
    assert config == load_checkpoint(run / "best.pt")[1] == TrainConfig(**record)
    resumed = train(
        TrainConfig(
            data=tiny_demos, out=str(old), cameras=["front", "top"], batch_size=16, epochs=2,
            frame_stride=3, precision="fp32", progress=False, tensorboard=False,
        )
    )  # fmt: skip
    assert [r["epoch"] for r in resumed.history] == [0, 1, 2]
    assert json.loads((old / "config.json").read_text()) == {**record, "out": str(old), "epochs": 2}
    # A changed setting of the run's own method is still "other settings", by its flag's name.
    with pytest.raises(clfd.DataError, match="other settings.*temperature: 0.5 -> 0.25"):
        train(TrainConfig.from_dict({**record, "out": str(old), "epochs": 3, "temperature": 0.25}))
