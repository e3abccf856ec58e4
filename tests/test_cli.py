"""The command line runs end to end (`clfd demo` itself is the quick reproduction, which
test_reproduce.py runs on a tiny setting)."""

import json
import subprocess
import sys

import clfd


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
