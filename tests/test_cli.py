"""The command line runs end to end."""

import subprocess
import sys


def test_demo_prints_alignment_errors_that_grow_with_view_noise():
    out = subprocess.run(
        [sys.executable, "-m", "clfd.cli", "demo"], capture_output=True, text=True, check=True
    ).stdout
    errors = [
        float(line.split(":")[1].split()[0])
        for line in out.splitlines()
        if line.startswith("  view noise")
    ]
    assert len(errors) == 4
    assert errors[0] == 0.0 and errors[-1] > errors[1]
