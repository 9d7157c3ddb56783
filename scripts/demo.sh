#!/usr/bin/env bash
# The README's main job: install; synthesise a small InternData-N1 style dataset; build
# the scene store (start observations, ESDF, navigation maps, goals, geodesic fields);
# train briefly (imitation pre-training, then SIDP fine-tuning) on CPU; print the
# one-shot metrics; write preview pictures to demo_out/previews/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
OUT=${1:-demo_out}
sidp-data demo "$OUT"
sidp-train run --store "$OUT/store" --out "$OUT/runs/imitation" --mode imitation --steps 60 --batch-size 8 --no-resume
sidp-train run --store "$OUT/store" --out "$OUT/runs/sidp" --mode sidp --steps 6 --batch-size 4 --no-resume \
  --init-checkpoint "$OUT/runs/imitation/checkpoints/step_000060.pt"
sidp-train eval --store "$OUT/store" --checkpoint "$OUT/runs/sidp/checkpoints/step_000006.pt" --max-episodes 40 \
  --rsr-episodes 8 --out "$OUT/eval"
SCENE=$(python -c "import sidp_data,sys; print(sidp_data.open_store(sys.argv[1]).scenes[0])" "$OUT/store")
sidp-train plan --store "$OUT/store" --checkpoint "$OUT/runs/sidp/checkpoints/step_000006.pt" --scene "$SCENE" \
  --start 0 --goal 2.0,0.5 --steps 5 --picture "$OUT/previews/plan.png"
