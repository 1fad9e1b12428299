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
# The Docker engine, Compose and the local base image (tests/test_docker.py; mostly downloads
# and unpacking, about 100 s on a fresh machine) are made beside the offline numerics, which
# keep no time; done before the timed tests start. A failure here is the Docker tests' to
# report (their fixture runs the same idempotent steps again).
prep=
if [ "$(id -u)" = 0 ] && [ -z "${NULLGUARD_NO_DOCKER_PREP:-}" ]; then
  { bash scripts/docker-test.sh engine && bash scripts/docker-test.sh compose \
      && bash scripts/docker-test.sh base; } >artifacts/docker-prepare.log 2>&1 &
  prep=$!
fi
.venv/bin/python -m pytest -m parallel -n auto || status=$?
[ -z "$prep" ] || wait "$prep" || echo "[test] Docker preparation failed (artifacts/docker-prepare.log)" >&2
started=
if [ -n "$prep" ] && grep -q "starting dockerd" artifacts/docker-prepare.log 2>/dev/null; then
  started=1  # the Docker tests' fixture stops it after them, as one it started itself
fi
NULLGUARD_DOCKER_ENGINE_STARTED=$started .venv/bin/python -m pytest -m "not parallel" \
  || { rc=$?; [ "$status" -ne 0 ] || status=$rc; }
[ -z "$started" ] || bash scripts/docker-test.sh stop-engine || true  # (if they did not run)
exit "$status"
