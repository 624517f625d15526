#!/usr/bin/env bash
# The main job on its defaults: set up, evolve a team briefly, fly it, write the recordings.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
exec mav-gs demo "$@"
