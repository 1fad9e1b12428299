#!/usr/bin/env bash
# Install nullguard into ./.venv (Python 3.11) with its test tools, and Debian's Chromium
# for the browser tests when running as root. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v chromium >/dev/null 2>&1 && [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "[install] apt-get install chromium (browser tests)"
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null
  else
    echo "[install] warning: no /usr/bin/chromium and not root: browser tests will be skipped" >&2
  fi
fi

if ! command -v pgrep >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q procps >/dev/null  # pgrep, for the demo test
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
      PY=$cand; break
    fi
  done
fi
[ -n "$PY" ] || { echo "[install] error: Python 3.11 is required (pybullet has wheels only up to 3.11)" >&2; exit 1; }

[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.nullguard-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[install] pip install -e '.[test,dev]' into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test,dev]'
  touch "$stamp"
fi
# Compile the detector's Numba kernels once (cached next to the sources), so that the first
# service or test to start does not spend seconds in the JIT.
.venv/bin/python - <<'PY'
import numpy as np
from detector import RobotModel, compile_kernels, null_space
for robot in ("iiwa", "panda"):
    compile_kernels(RobotModel.preset(robot))
null_space(RobotModel.preset("iiwa").frame_jacobian(np.full(7, 0.3)))
PY
echo "[install] ok: $(.venv/bin/nullguard version)"
