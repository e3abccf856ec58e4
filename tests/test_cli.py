"""The command line runs end to end (`clfd demo` itself is the quick reproduction, which
test_reproduce.py runs on a tiny setting)."""

import dataclasses
import json
import subprocess
import sys

import clfd
import pytest
from clfd import cli, env
from clfd.rl import RLConfig


def _clfd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clfd.cli", *args], capture_output=True, text=True, check=False
    )


def test_info_check_and_help(tiny_demos):
    info = _clfd("info")
    assert info.returncode == 0 and "metric kernels:" in info.stdout
    check = _clfd("gen-demos", "--out", tiny_demos, "--check")
    assert check.returncode == 0 and "0 problem(s)" in check.stdout
    # clfd-gen-demos's form too, with its output (#18: one --check syntax for both).
    same = _clfd("gen-demos", "--check", tiny_demos)
    assert same.returncode == 0, same.stderr
    assert same.stdout == check.stdout == f"{tiny_demos}: 3 demo files, 0 problem(s)\n"
    help_text = _clfd("reproduce", "--help").stdout
    assert "quick" in help_text and "paper" in help_text and "--data" in help_text
    version = _clfd("--version")
    assert version.returncode == 0 and version.stdout == f"clfd {clfd.__version__}\n"


def test_train_from_a_config_file_with_command_line_overrides(tiny_demos, tmp_path):
    config = tmp_path / "run.toml"
    config.write_text(f'data = "{tiny_demos}"\ncameras = ["front", "top"]\nepochs = 5\n')
    out = tmp_path / "run"
    result = _clfd("train", "--config", str(config), "--epochs", "1", "--batch-size", "16",
                   "--frame-stride", "3", "--out", str(out), "--no-progress")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "best val alignment error" in result.stdout
    saved = json.loads((out / "config.json").read_text())
    assert (
        saved["epochs"] == 1
        and saved["batch_size"] == 16
        and saved["cameras"]
        == [
            "front",
            "top",
        ]
    )
    bad = _clfd("train", "--data", tiny_demos, "--method", "simclr", "--no-progress")
    assert bad.returncode != 0 and "method must be one of clfd, tcn, cmc" in bad.stderr


def test_bad_gen_demos_flags_were_tracebacks_now_clear_errors_and_nothing_written(tmp_path):
    out = tmp_path / "never"
    for flags, message in (
        (["--demos", "-3"], "demos must be an integer >= 1, got -3"),
        (["--demos", "0"], "demos must be an integer >= 1, got 0"),
        (["--res", "-5"], "resolution must be an integer >= 1, got -5"),
        (["--jobs", "-1"], "jobs must be an integer >= 0, got -1"),
        (["--shard", "3"], "--shard must be i/n, e.g. 0/2, got '3'"),
        (["--shard", "2/2"], "shard must be (i, n) with 0 <= i < n"),
        (["--splits", "1/1"], "--splits must be train/val/test"),
        (["--cameras", "front,front"], "cameras are listed twice"),
    ):
        result = _clfd("gen-demos", "--out", str(out), *flags)
        assert result.returncode == 2, (flags, result.stderr)
        assert message in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert not out.exists()


def test_rendering_without_xdg_runtime_dir_prints_no_mesa_error():
    # Mesa printed "error: XDG_RUNTIME_DIR is invalid or not set" twice per process; users
    # read "error". The extension gives the process a private runtime directory instead.
    import os

    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"}
    code = "from clfd import _native; print(_native.Sim(seed=0).render(['front'], 16).shape)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False
    )
    assert result.returncode == 0 and "(1, 16, 16, 3)" in result.stdout, result.stderr
    assert "XDG_RUNTIME_DIR" not in result.stderr and "error" not in result.stderr.lower()


def _help(parser) -> dict[str, str]:
    """Each flag's help text, as ``-h`` prints it (on one line)."""
    texts = {}
    for action in parser._actions:
        for flag in action.option_strings:
            texts[flag] = " ".join((action.help or "").split()) % {}
    return texts


def test_every_commands_flags_have_help_choices_and_say_which_are_required():
    # Every flag printed "(default: )" or nothing; --method took any string until validate.
    # import-videos and export-lerobot had raw argparse flags with no default shown (#30).
    for name in cli._commands():
        parser = cli.command_parser(name)
        for flag, text in _help(parser).items():
            assert text and not text.endswith("(default: )"), (parser.prog, flag, text)
            if flag not in ("-h", "--help", "--config"):
                assert "(default: " in text or "(required" in text, (parser.prog, flag, text)
    for name in ("train", "rl", "import-videos", "export-lerobot"):
        required = "--data" if name in ("train", "rl") else "--out"
        assert _help(cli.command_parser(name))[required].endswith("(required)"), name
    train_parser, rl_parser = cli.command_parser("train"), cli.command_parser("rl")
    usage = " ".join(train_parser.format_help().split())
    assert "--method {clfd,tcn,cmc,tcc}" in usage and "--encoder {resnet18,tcn}" in usage
    assert "--data-resolution" not in usage  # recorded by the trainer, not a setting
    train_help = _help(train_parser)
    assert train_help["--batch-size"] == "pairs per batch and process (default: 32)"
    assert train_help["--cameras"].endswith("(default: all of the data set's)")
    assert train_help["--augment"].endswith("(default: off)")
    rl_usage = " ".join(rl_parser.format_help().split())
    assert "--goal {embedding,box,reach}" in rl_usage and "--stage {pick,place}" in rl_usage
    result = _clfd("train", "-h")
    assert result.returncode == 0 and "--method {clfd,tcn,cmc,tcc}" in result.stdout


def test_gen_demos_and_reproduce_flags_have_help_defaults_and_choices_too():
    import argparse

    from clfd import flags, reproduce
    from clfd.cli import GenDemosArgs

    gen = argparse.ArgumentParser()
    flags.add_arguments(gen, GenDemosArgs)
    rep = argparse.ArgumentParser()
    reproduce.add_arguments(rep)
    for parser in (gen, rep):
        for flag, text in _help(parser).items():
            if flag not in ("-h", "--help"):
                assert "(default: " in text or "(required" in text, (flag, text)
    defaults = clfd._native.generate_defaults()
    assert _help(gen)["--demos"] == f"demos to generate (default: {defaults['demos']})"
    assert _help(gen)["--out"].endswith("(required, unless --check DIR)")
    assert flags.given(gen.parse_args([]), GenDemosArgs) == {}  # unset: the simulator's
    usage = " ".join(rep.format_help().split())
    assert "--profile {quick,standard,invariant,paper}" in usage and "--no-progress" in usage
    args = rep.parse_args(["--profile", "standard", "--epochs", "3", "--methods", "clfd,tcc"])
    profile = reproduce.ReproduceArgs(**flags.given(args, reproduce.ReproduceArgs))
    chosen = profile.profile_to_run()
    assert (chosen.name, chosen.train.epochs, chosen.methods) == ("standard", 3, ("clfd", "tcc"))
    assert chosen.seeds == reproduce.PROFILES["standard"].seeds  # not given: the profile's
    with pytest.raises(clfd.InvalidInputError, match="methods must be one of.*'simclr'"):
        reproduce.ReproduceArgs(methods=["clfd", "simclr"]).validate()


def test_rl_config_allows_the_values_the_environment_takes():
    choices = {f.name: f.metadata.get("choices") for f in dataclasses.fields(RLConfig)}
    for name, allowed in (("stage", env.STAGES), ("goal", env.GOALS), ("actions", env.ACTIONS),
                          ("scenes", env.SCENES), ("reward", ("dense", "sparse"))):  # fmt: skip
        assert set(choices[name]) == set(allowed), name
    with pytest.raises(clfd.InvalidInputError, match="goal must be one of"):
        RLConfig(data="x", goal="cube").validate()


def test_no_progress_hides_the_bars_but_not_the_epoch_lines(tiny_demos, tmp_path):
    result = _clfd("train", "--data", tiny_demos, "--out", str(tmp_path / "run"),
                   "--cameras", "front,top", "--epochs", "1", "--batch-size", "16",
                   "--frame-stride", "3", "--no-progress", "--no-tensorboard")  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if "] epoch " in line]
    assert [line.split("] epoch ")[1].split(":")[0] for line in lines] == ["0", "1"], lines
    # Epoch 0 is the untrained encoder: it says so, not "loss nan, 0 img/s" (#31).
    assert ": untrained, val AE " in lines[0] and "nan" not in lines[0], lines
    assert "img/s" in lines[1]
    assert "\r" not in result.stderr and "it/s" not in result.stderr  # no tqdm bar


@pytest.mark.parametrize(
    "command",
    ["info", "demo", "gen-demos", "train", "embed", "evaluate", "reproduce", "import-videos",
     "export-lerobot", "rl"],
)  # fmt: skip
def test_every_subcommand_help_renders(command, capsys):
    # Regression test for #31: a "%" in evaluate's docstring made `clfd -h` print a dict.
    from clfd.cli import main

    with pytest.raises(SystemExit) as exit_:
        main([command, "-h"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith("usage: ")
    with pytest.raises(SystemExit):
        main(["-h"])
    top = capsys.readouterr().out
    assert "{'" not in top and "evaluate" in top and "10/50/100 % labels" in top


def test_a_small_data_set_gives_every_split_a_demo(tmp_path):
    # Regression test for #31: 4 demos at the default 100/25/25 were split 3/0/1 and could not
    # be trained ("no demos in split 'val'").
    from clfd import data

    out = tmp_path / "four"
    data.generate(out, demos=4, resolution=8, cameras=["front"], robot_urdf=None, progress=False)
    store = data.DemoStore(str(out))
    assert data.manifest(store)["splits"] == [2, 1, 1]
    assert sorted(d["split"] for d in store.demos()) == ["test", "train", "train", "val"]
