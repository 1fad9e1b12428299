#!/usr/bin/env bash
# The test command: install what is missing (see install.sh), then run the whole suite.
#
# With arguments: one pytest run with them. Without: the whole suite in two runs, the
# offline numerics (marked `parallel`: no service, no port, no clock) on every core, then
# everything that starts services, opens ports or keeps time, one test at a time (on two
# cores, a second test beside a 1 kHz stack makes both miss their deadlines). Both runs
# always happen; the status is the first failure's.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
mkdir -p artifacts
if [ "$#" -gt 0 ]; then
  exec .venv/bin/python -m pytest "$@"
fi
status=0
.venv/bin/python -m pytest -m parallel -n auto || status=$?
.venv/bin/python -m pytest -m "not parallel" || { rc=$?; [ "$status" -ne 0 ] || status=$rc; }
exit "$status"
