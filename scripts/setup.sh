#!/usr/bin/env bash
# Install mavswarm and everything it needs on a fresh machine (idempotent). Sourced by demo.sh and
# test.sh; CI runs test.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install --quiet --disable-pip-version-check -e ".[test,ray,qd]"
# MAVProxy, the real MAVLink client the swarm tests attach: --no-deps keeps its GUI stacks out
# (it needs only pymavlink, installed above, and pyserial).
"$PY" -m pip install --quiet --disable-pip-version-check --no-deps mavproxy==1.8.75 pyserial
# rerun: never phone home from here (the SDK writes .rrd files only; the viewer is not started).
rerun analytics disable >/dev/null 2>&1 || true
export RERUN_ANALYTICS=0
