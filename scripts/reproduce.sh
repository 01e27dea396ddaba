#!/usr/bin/env bash
# The whole chain, collection to tables: scripts/reproduce.sh --scale small|paper [--out DIR]
#
#   small  fits about 2 hours of background running on a 2-core CPU:
#          2,000 episodes; reward 3,000 steps (x4: LOReL, -PM, two ablations);
#          dynamics 3,000 steps; LCBC/LCRL 2,000 steps each; 10 trials per task per seed, 2 seeds
#          (the true-simulator planners 5). Results are copied to results/small/.
#   paper  the paper's sizes, for a GPU machine: 50,000 episodes, reward 400k steps at lr 1e-5,
#          dynamics 300k steps, 3 seeds x 100 trials.
#
# Every stage resumes after an interruption: collection skips finished episodes, training
# continues its last checkpoint (--resume), evaluation skips trials already in trials.jsonl;
# finished stages are marked in $OUT/.done and skipped. Each stage's time goes to stage_times.txt.
set -euo pipefail
cd "$(dirname "$0")/.."

SCALE=small
OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) SCALE=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    -h|--help) sed -n 2,15p "$0"; exit 0 ;;
    *) echo "reproduce.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
OUT=${OUT:-runs/reproduce-$SCALE}
LOREL=${LOREL:-.venv/bin/lorel}
PY=${PY:-.venv/bin/python}
WORKERS=${WORKERS:-$(nproc)}
THREADS=${THREADS:-$(nproc)}

case "$SCALE" in
  small)
    EPISODES=2000; SEED=0
    REWARD_ARGS="--steps 3000 --eval-every 250"
    DYN_ARGS="--steps 3000"
    BL_ARGS="--steps 2000"
    EVAL_ARGS="--trials 10 --seeds 2 --sim-trials-factor 0.5"
    ;;
  paper)
    EPISODES=50000; SEED=0
    REWARD_ARGS="--steps 400000 --lr 1e-5 --eval-every 5000"
    DYN_ARGS="--steps 300000"
    BL_ARGS="--steps 400000 --lr 1e-5"
    EVAL_ARGS="--trials 100 --seeds 3"
    ;;
  *) echo "reproduce.sh: --scale must be small or paper" >&2; exit 2 ;;
esac

export MUJOCO_GL=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
mkdir -p "$OUT/.done"
EPS=$OUT/episodes
SNAP=$OUT/snapshot
CK=$OUT/checkpoints

stage() {
  local name=$1; shift
  if [ -f "$OUT/.done/$name" ]; then echo "== $name: done before, skipped"; return; fi
  echo "== $name: $*"
  local t0; t0=$(date +%s)
  "$@"
  local dt=$(( $(date +%s) - t0 ))
  echo "$name ${dt}s" >> "$OUT/stage_times.txt"
  touch "$OUT/.done/$name"
  echo "== $name: ${dt}s"
}

snapshot() {
  # A half-written snapshot never has a manifest; start such a folder over.
  [ -f "$SNAP/manifest.json" ] || rm -rf "$SNAP"
  $LOREL snapshot --episodes "$EPS" --out "$SNAP" > "$OUT/snapshot.json"
}

reward() {  # name, extra flags
  local name=$1; shift
  $LOREL reward train --snapshot "$SNAP" --out "$CK/$name" --threads "$THREADS" --resume $REWARD_ARGS "$@"
}

stage collect      $LOREL collect --episodes $EPISODES --workers "$WORKERS" --seed $SEED --out "$EPS"
stage snapshot     snapshot
stage reward       reward reward
stage dynamics     $LOREL dynamics train --snapshot "$SNAP" --out "$CK/dynamics" --threads "$THREADS" --resume $DYN_ARGS
stage reward_pm    reward reward_pm --no-pretrained-lm
stage reward_no_flipped reward reward_no_flipped --no-flipped-negatives
stage reward_no_diff    reward reward_no_diff --no-different-negatives
stage lcbc         $LOREL baselines train-lcbc --snapshot "$SNAP" --out "$CK/lcbc" --threads "$THREADS" --resume $BL_ARGS
stage lcrl         $LOREL baselines train-lcrl --snapshot "$SNAP" --out "$CK/lcrl" --threads "$THREADS" --resume $BL_ARGS
stage reward_report   $LOREL reward report --checkpoint "$CK/reward" --out "$OUT/reward_report"
stage dynamics_report $LOREL dynamics report --checkpoint "$CK/dynamics" --out "$OUT/dynamics_report"
stage evaluate     $LOREL evaluate --experiment all --out "$OUT/eval" --workers "$WORKERS" $EVAL_ARGS \
                     --reward "$CK/reward" --reward-pm "$CK/reward_pm" --reward-no-flipped "$CK/reward_no_flipped" \
                     --reward-no-diff "$CK/reward_no_diff" --dynamics "$CK/dynamics" --lcbc "$CK/lcbc" --lcrl "$CK/lcrl"

if [ "$SCALE" = small ]; then
  $PY scripts/collect_results.py --run "$OUT" --dest results/small --scale "$SCALE"
fi
echo "== all stages done; times in $OUT/stage_times.txt"
