#!/usr/bin/env bash
# The v2 recipe's background work on a 2-core CPU, resumable: one core renders, the other trains.
#   nohup bash scripts/recipe_v2.sh > "$URBANLIGHT_HOME/logs/recipe_v2.log" 2>&1 &
# 1. Dome shards for stage 1 (python -m model.synth domes; skipped where they exist): 1,000 validation domes
#    (seeds 4,000,000-4,000,999), then 52,000 training domes.
# 2. The renderer (scripts/render_queue.sh, ONLY=${ONLY:-full}, 1 thread, niced) in the background.
# 3. The recipe urbanlight-small-v2 (1 thread) once the first full sample exists. On a machine without the run it
#    restores model/weights/progress/recipe-urbanlight-small-v2 first, and saves the run's progress there every 20
#    minutes (commit model/weights/progress before the session ends).
#    The photo-only samples (train_photo_v4) and val_ood are passed where rendered, val_v4 always (the steps after
#    stage 2 read them: render them with ONLY=photo / the whole queue before those steps, then restart this script).
# Set NO_RENDER=1 to leave the renderer out, RUN to name another run, EXTRA for more recipe flags.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
export URBANLIGHT_HOME=${URBANLIGHT_HOME:-$HOME/.cache/urbanlight}
H=$URBANLIGHT_HOME; D="$H/data"; RUN=${RUN:-recipe-urbanlight-small-v2}
mkdir -p "$H/logs" "$H/runs" "$D/val_v4" "$D/train_full_v4"
export OMP_WAIT_POLICY=PASSIVE
if [ "${NO_RENDER:-0}" != 1 ] && ! pgrep -f "scripts/render_queue.sh" >/dev/null; then
  ONLY=${ONLY:-full} THREADS=1 nohup nice -n 5 bash scripts/render_queue.sh >> "$H/logs/render_queue.log" 2>&1 &
  echo "renderer started (log $H/logs/render_queue.log)"
fi
"$PY" -m model.synth domes --out "$D/domes_val" --seeds 4000000:4001000 --per-shard 500 --threads 1 \
  || exit 1
"$PY" -m model.synth domes --out "$D/domes" --seeds 0:52000 --per-shard 1000 --threads 1 || exit 1
until ls "$D"/train_full_v4/*/meta.json >/dev/null 2>&1; do sleep 30; done  # the recipe reads one full sample
has() { ls "$1"/*/meta.json >/dev/null 2>&1; }
more=()  # the photo-only samples and the validation samples of the later steps, where rendered
if has "$D/train_photo_v4"; then more+=(--data "$D/train_photo_v4"); fi
if has "$D/val_ood"; then more+=(--val "$D/val_ood"); fi
more+=(--val "$D/val_v4")  # trunk-sun's model choice; the queue renders val_v4 after the first full chunk
exec "$PY" -m model.train recipe urbanlight-small-v2 --run "$RUN" --data "$D/train_full_v4" --domes "$D/domes" \
  --val-domes "$D/domes_val" --val-probes "$D/val_v4" --threads 1 --save-progress 20 "${more[@]}" ${EXTRA:-}
