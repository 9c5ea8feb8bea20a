#!/usr/bin/env bash
# Render the clean data sets in order, resumably (each `generate` skips finished samples), into $URBANLIGHT_HOME/data.
#   nohup nice -n 5 bash scripts/render_queue.sh > "$URBANLIGHT_HOME/logs/render_queue.log" 2>&1 &
# Evaluation sets first (val_ood, heldout_v2, test_ood), the first training chunks, the in-domain validation set
# val_v4, then training data in alternating chunks of full samples (two lightings per scene, for the pair losses, the
# SH add-on and the baseline) and photo-only samples (one lighting per scene).
# DRY_RUN=1 prints the commands instead of running them. ONLY=full renders only the full training chunks and val_v4
# (the local autoencoder's data); ONLY=photo only the photo-only chunks. THREADS=N passes --threads N to the renderer.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
H=${URBANLIGHT_HOME:-$HOME/.cache/urbanlight}
D="$H/data"
run() {  # out seeds lightings [flags...]
  local out=$1 seeds=$2 lights=$3; shift 3
  local cmd=("$PY" -m model.synth generate --out "$D/$out" --seeds "$seeds" --lightings "$lights" "$@")
  if [ -n "${THREADS:-}" ]; then cmd+=(--threads "$THREADS"); fi
  if [ "${DRY_RUN:-0}" = 1 ]; then echo "${cmd[*]}"; return 0; fi
  echo "== $(date -u +%FT%TZ) $out $seeds x$lights $*"
  "${cmd[@]}" || echo "!! $out $seeds exited $?"
}
if [ -z "${ONLY:-}" ]; then
  run val_ood 2000000:2000300 1
  run heldout_v2 1000000:1000500 1
  run test_ood 2000300:2000600 1
fi
ONLY=${ONLY:-}
for i in $(seq 0 19); do
  if [ "$ONLY" != photo ]; then run train_full_v4 $((250 * i)):$((250 * i + 250)) 2; fi
  if [ "$ONLY" != full ]; then run train_photo_v4 $((100000 + 2000 * i)):$((102000 + 2000 * i)) 1 --photo-only; fi
  if [ "$i" = 0 ] && [ "$ONLY" != photo ]; then run val_v4 1576:1826 1; fi
done
