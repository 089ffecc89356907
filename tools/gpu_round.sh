#!/bin/bash
# One prepared training round for a GPU machine lent for a few minutes (weights/MODEL_CARD.md,
# "The next levers"): build synthetic data on the machine's cores while the GPU trains on it,
# and leave the weights and logs in OUT_DIR for the held-out rule to judge on a CPU afterwards.
#
#   bash tools/gpu_round.sh OUT_DIR TEXTURES
#
# Run from the repository root; nothing is installed (PYTHONPATH=src), so the machine needs
# torch, opencv-python-headless, click, numpy, rich and pillow. TEXTURES is a folder of photos
# (imp data synthetic --textures; on a device machine copy it into the checkout and carry it),
# or the word `procedural` for procedural surfaces only (--procedural-textures).
#
# What it trains, and why: the CPU runs saw a median of ~270 keypoints per sample in batches
# of 4 (the smallest pair of each batch), against 2048 at test time, because bigger samples were
# 2x slower per step there, and 2000 steps in all. A GPU affords batches of similar-sized pairs
# (--group-by-size) at up to 1024 keypoints, a larger batch, fresh pairs and more steps.
# By default it trains FROM SCRATCH (INIT=scratch, T = 6, lr 3e-4, 200 warm-up steps, decay over
# the last 30 %) on default + wide-baseline pairs, half of them cropped. Fine-tuning the shipped
# weights further on this data lost held-out accuracy twice on the CPU (model card, round H:
# this script's recipe at batch 8, 250 steps, lost 4.4 AUC@10 on default pairs), so
# INIT=weights/imp_rootsift.pt (lr 1e-4, 50 warm-up steps, decay over the last half) is there
# to try, not the default.
#
# Real photographs: REAL="CACHE_A CACHE_B ..." adds caches made by `imp data sfm` (real photo
# folders labelled through Structure-from-Motion; carry them with the checkout) to the training
# draws, each given REAL_REPEAT times (default 2: real pairs are few beside the synthetic ones,
# and the trainer draws from all pairs alike). FEATURES (rootsift) is the feature type of every
# cache and of the network: `aliked` needs the ALIKED weights on the machine
# (IMPCLI_ALIKED_WEIGHTS, or the checkout's weights/ folder), and the real caches of that type.
#
# Knobs (environment): MINUTES of training (default 5), BATCH (16), KEYPOINTS (1024), LR,
# NUM_TRAIN / NUM_WIDE / NUM_VAL pairs to build (6000 / 3000 / 100; seeds 10, 11 and 12
# million on, never used by the shipped data or any held-out set), WORKERS (all cores),
# DEVICE (auto), SEED (0), INIT (scratch or a weights file), PROBE_STEPS (20: steps timed first
# to size the run to MINUTES).
set -euo pipefail

OUT_DIR=${1:?usage: bash tools/gpu_round.sh OUT_DIR TEXTURES (a folder of photos, or: procedural)}
TEXTURES=${2:?usage: bash tools/gpu_round.sh OUT_DIR TEXTURES (a folder of photos, or: procedural)}
MINUTES=${MINUTES:-5}
BATCH=${BATCH:-16}
KEYPOINTS=${KEYPOINTS:-1024}
NUM_TRAIN=${NUM_TRAIN:-6000}
NUM_WIDE=${NUM_WIDE:-3000}
NUM_VAL=${NUM_VAL:-100}
WORKERS=${WORKERS:-$(nproc)}
DEVICE=${DEVICE:-auto}
SEED=${SEED:-0}
INIT=${INIT:-scratch}
if [ "$INIT" = scratch ]; then
  LR=${LR:-3e-4}; schedule=(--blocks 6 --warmup 200 --decay-start 0.7)
else
  LR=${LR:-1e-4}; schedule=(--init "$INIT" --warmup 50 --decay-start 0.5)
fi
PROBE_STEPS=${PROBE_STEPS:-20}
CACHE=${CACHE:-/tmp/impcli-gpu-cache}
FEATURES=${FEATURES:-rootsift}
REAL=${REAL:-}
REAL_REPEAT=${REAL_REPEAT:-2}

export PYTHONPATH=src${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 OMP_WAIT_POLICY=PASSIVE
PY=${PYTHON:-python3}
if [ "$TEXTURES" = procedural ]; then
  textures=(--procedural-textures)
else
  [ -d "$TEXTURES" ] || { echo "error: texture folder not found: $TEXTURES" >&2; exit 2; }
  textures=(--textures "$TEXTURES")
fi
[ "$INIT" = scratch ] || [ -f "$INIT" ] || { echo "error: starting weights not found: $INIT" >&2; exit 2; }
real=()
for cache in $REAL; do
  [ -f "$cache/cache.json" ] || { echo "error: not a training cache (no cache.json): $cache" >&2; exit 2; }
  for _ in $(seq "$REAL_REPEAT"); do real+=(--data "$cache"); done
done
mkdir -p "$OUT_DIR" "$CACHE"
log() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$OUT_DIR/round.log"; }
log "device $($PY -c 'import torch; print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu")'), $WORKERS workers; init $INIT, lr $LR, batch $BATCH, $KEYPOINTS keypoints, $FEATURES features"
[ -z "$REAL" ] || log "real caches ($REAL_REPEAT x each): $REAL"

# Data: small shards, so that training can start on the first ones; the trainer re-lists its
# caches every 200 steps and picks up the rest as they land. Half the cores build each set.
half=$(( WORKERS > 1 ? WORKERS / 2 : 1 ))
$PY -m impcli data synthetic "$CACHE/val" --start 12000000 --num "$NUM_VAL" --workers "$WORKERS" "${textures[@]}" \
    --features "$FEATURES" --shard-size 10 2>>"$OUT_DIR/data.log"
setsid $PY -m impcli data synthetic "$CACHE/train" --start 10000000 --num "$NUM_TRAIN" --workers "$half" \
    "${textures[@]}" --features "$FEATURES" --shard-size 50 2>>"$OUT_DIR/data.log" &
builders=$!
setsid $PY -m impcli data synthetic "$CACHE/wide" --start 11000000 --num "$NUM_WIDE" --workers "$half" \
    "${textures[@]}" --features "$FEATURES" --shard-size 50 --baseline 0.3 1.1 --max-rotation 60 2>>"$OUT_DIR/data.log" &
builders="$builders $!"
until ls "$CACHE"/train/*.npz >/dev/null 2>&1 && ls "$CACHE"/wide/*.npz >/dev/null 2>&1; do sleep 2; done
log "first shards built; validation set of $NUM_VAL pairs"

train() {  # out_dir steps
  $PY -m impcli train --data "$CACHE/train" --data "$CACHE/wide" "${real[@]}" --val "$CACHE/val" --out "$1" \
      --features "$FEATURES" "${schedule[@]}" \
      --steps "$2" --batch-size "$BATCH" --keypoints "$KEYPOINTS" --group-by-size --crop 0.5 --lr "$LR" \
      --device "$DEVICE" --seed "$SEED" --val-every "$2"
}

# Size the run to the time budget from a short probe (the first steps include start-up, so
# the estimate errs on the short side). Memory grows with BATCH x KEYPOINTS^2 (attention and
# Sinkhorn per block): 16 x 1024 in float32 outgrew 24 GiB on a CPU. A probe that runs out of
# memory is tried again with half the batch.
until train "$CACHE/probe" "$PROBE_STEPS" > "$OUT_DIR/probe.log" 2>&1; do
  if [ "$BATCH" -gt 1 ] && grep -qi "out of memory" "$OUT_DIR/probe.log"; then
    BATCH=$(( BATCH / 2 )); rm -rf "$CACHE/probe"; log "out of memory: batch $BATCH"
  else
    log "the probe failed:"; tail -n 5 "$OUT_DIR/probe.log" | tee -a "$OUT_DIR/round.log"; exit 1
  fi
done
per_step=$($PY -c "import json,sys; r=[json.loads(l) for l in open(sys.argv[1])]; print(max(x['sec_per_step'] for x in r if 'sec_per_step' in x))" "$CACHE/probe/log.jsonl")
steps=$($PY -c "import sys; print(max(10, int(float(sys.argv[1]) * 60 / float(sys.argv[2]))))" "$MINUTES" "$per_step")
log "probe: ${per_step}s a step at batch $BATCH; training $steps steps (about $MINUTES min)"

# The run folder stays out of OUT_DIR: its resumable checkpoint (optimizer state) is 3x the
# weights, too large to bring back from a device machine.
train "$CACHE/run" "$steps" > "$OUT_DIR/train.log" 2>&1
log "trained; $(ls "$CACHE"/train/*.npz "$CACHE"/wide/*.npz | wc -l) shards of 50 pairs built by then"
for pid in $builders; do kill -- -"$pid" 2>/dev/null || true; done  # each builder and its pool
wait 2>/dev/null || true
cp "$CACHE/run/model.pt" "$CACHE/run/log.jsonl" "$CACHE/run/train_config.json" "$OUT_DIR/"
log "weights: $OUT_DIR/model.pt"
