#!/usr/bin/env bash
# The test command: install what is missing (see install.sh), then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
mkdir -p artifacts
exec .venv/bin/python -m pytest "$@"
