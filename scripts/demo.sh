#!/usr/bin/env bash
# The README's main job: install, then synthesise a small InternData-N1 style dataset,
# build the scene store, print what it holds and write preview pictures to demo_out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
sidp-data demo "${1:-demo_out}"
