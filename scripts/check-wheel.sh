#!/usr/bin/env bash
# The wheel works outside the repository: `maturin build --release`, install it in a fresh
# venv, then from another directory import clfd, run one metric, generate a one-demo data
# set and read a frame back. Part of `make test`, so packaging cannot rot unnoticed.
#
# The venv borrows the dependencies (numpy, ...) of VENV through a path entry rather than
# installing them again (no network, seconds not minutes); the repository's editable install
# is not on that path, so `import clfd` can only find the wheel.
set -euo pipefail
VENV=${VENV:-.venv}
repo=$(pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

if ! VIRTUAL_ENV=$repo/$VENV "$VENV/bin/maturin" build --release --quiet --out "$tmp/dist" \
  --interpreter "$VENV/bin/python" >"$tmp/build.log" 2>&1; then
  cat "$tmp/build.log" >&2
  exit 1
fi
"$VENV/bin/python" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --no-deps --no-index "$tmp"/dist/clfd-*.whl
deps=$("$VENV/bin/python" -c 'import numpy, pathlib; print(pathlib.Path(numpy.__file__).parents[1])')
site=$("$tmp/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$deps" > "$site/_clfd_wheel_check_deps.pth"

mkdir "$tmp/elsewhere"
cd "$tmp/elsewhere"
"$tmp/venv/bin/python" - "$tmp" <<'PY'
import pathlib
import sys

import numpy as np

import clfd
from clfd import data, metrics

root = pathlib.Path(sys.argv[1])
where = pathlib.Path(clfd.__file__).resolve()
assert root / "venv" in where.parents, f"clfd came from {where}, not the wheel"
rng = np.random.default_rng(0)
a = rng.standard_normal((20, 8)).astype(np.float32)
error = metrics.alignment_error(a, a)
assert error == 0.0, error
out = root / "demos"
report = data.generate(out, demos=1, resolution=8, cameras=["front"], splits=(1, 0, 0),
                       robot_urdf=None, jobs=1, progress=False)
store = data.DemoStore(out)
frame = store.read_frame(0, 0, "front")
assert report["written"] == 1 and frame.shape == (8, 8, 3) and frame.any(), frame.shape
print(f"wheel check: clfd {clfd.__version__} from {where.parent}: alignment error {error}, "
      f"frame {frame.shape} of a {store.demos()[0]['steps']}-step demo")
PY
