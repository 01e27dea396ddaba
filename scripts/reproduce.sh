#!/usr/bin/env bash
# The whole chain, collection to tables: scripts/reproduce.sh --scale small|paper [--out DIR]
#                                          [--mug-slides limited|unlimited]
#
#   small  fits about 2 hours of a 2-core CPU:
#          2,000 episodes; five rewards of 3,800 steps each: LOReL at training seeds 0 and 1, -PM, without
#          different-instruction negatives and without flipped negatives (this one at lr 3e-4); dynamics
#          4,200 steps; LCBC/LCRL 2,400 steps each (the bf16/torch.compile training path of
#          benchmarks/train_speed.py; two trainings at a time, one thread each; every training also stops
#          at a wall-time cap and says so in its log, and the last stage prints the steps each model got).
#          The step counts are those of results/small (3,000 / 3,000 / 2,000, commit 96964a5) scaled by the
#          training path's measured gain since (results/speed/README.md: fast over fp32 at one thread, reward
#          compiled 2.62x -> 3.36x, dynamics 1.55x -> 1.94x, LCBC 2.09x -> 2.50x, LCRL 1.78x -> 2.06x), so
#          the same wall time; dynamics then 3,800 -> 4,200 for its compiled decoder (600-step trainings side
#          by side, one thread each: 124 against 138 s; results/speed/dynamics_compile/);
#          evaluation: 50 trials per task per seed, 2 seeds (600 a method; seed s plans with reward
#          training seed s), true-simulator planners 15 per task per seed (180 a method), rephrasings
#          6 per task, category and seed, ablations 25 per task per seed.
#          Results are copied to results/small/ (results/small-unlimited/ with --mug-slides unlimited).
#   paper  the paper's sizes, for a GPU machine: 50,000 episodes, reward 400k steps at lr 1e-5,
#          dynamics 300k steps, 3 seeds x 100 trials.
#   --mug-slides  the scene variant the data is collected in (docs/scene.md, "Mug slides"; default: the
#          scene's default, limited); the trainings record it and the evaluation plans in it.
#
# Every stage resumes after an interruption: collection skips finished episodes, training
# continues its last checkpoint (--resume), evaluation skips trials already in trials.jsonl;
# finished stages are marked in $OUT/.done and skipped. Each stage's time goes to stage_times.txt,
# each training's output to $OUT/<stage>.log.
set -euo pipefail
cd "$(dirname "$0")/.."

SCALE=small
OUT=""
MUG_SLIDES=""
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) SCALE=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --mug-slides) MUG_SLIDES=$2; shift 2 ;;
    -h|--help) sed -n 2,23p "$0"; exit 0 ;;
    *) echo "reproduce.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
OUT=${OUT:-runs/reproduce-$SCALE}
LOREL=${LOREL:-.venv/bin/lorel}
PY=${PY:-.venv/bin/python}
WORKERS=${WORKERS:-$(nproc)}
# Trainings run two at a time; each gets half the cores.
THREADS=${THREADS:-$(( $(nproc) > 1 ? $(nproc) / 2 : 1 ))}

case "$SCALE" in
  small)
    EPISODES=2000
    REWARD_ARGS="--steps 3800 --eval-every 200 --lr 1e-3 --max-minutes 30"
    ABL_ARGS=$REWARD_ARGS
    # Without flipped negatives neither the images nor the text alone tell positives from negatives; at
    # lr 1e-3 the image latent then collapses and the head's units die, and the run sits at the class
    # prior (1,200 steps in the first small run). lr 3e-4 keeps the image path and leaves the prior
    # (docs/protocol.md, "Training"); the summary's left_prior says whether it did.
    NOFLIP_ARGS="--steps 3800 --eval-every 200 --lr 3e-4 --max-minutes 30"
    DYN_ARGS="--steps 4200 --eval-every 200 --ckpt-every 200 --max-minutes 30"
    BL_ARGS="--steps 2400 --lr 1e-4 --eval-every 200 --ckpt-every 200 --max-minutes 10"
    EVAL_ARGS="--trials 50 --seeds 2 --sim-trials-factor 0.3 --gen-trials 6 --ablation-trials 25"
    ;;
  paper)
    EPISODES=50000
    REWARD_ARGS="--steps 400000 --lr 1e-5 --eval-every 5000"
    ABL_ARGS=$REWARD_ARGS
    NOFLIP_ARGS=$REWARD_ARGS
    DYN_ARGS="--steps 300000 --eval-every 5000 --ckpt-every 5000"
    BL_ARGS="--steps 400000 --lr 1e-5 --eval-every 5000 --ckpt-every 5000"
    EVAL_ARGS="--trials 100 --seeds 3"
    ;;
  *) echo "reproduce.sh: --scale must be small or paper" >&2; exit 2 ;;
esac
case "$MUG_SLIDES" in
  "") MUG_ARGS=""; DEST=results/small ;;
  limited) MUG_ARGS="--mug-slides limited"; DEST=results/small ;;
  unlimited) MUG_ARGS="--mug-slides unlimited"; DEST=results/small-unlimited ;;
  *) echo "reproduce.sh: --mug-slides must be limited or unlimited" >&2; exit 2 ;;
esac

export MUJOCO_GL=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
mkdir -p "$OUT/.done"
EPS=$OUT/episodes
SNAP=$OUT/snapshot
CK=$OUT/checkpoints

stage() {  # name, then a function or command
  local name=$1; shift
  if [ -f "$OUT/.done/$name" ]; then echo "== $name: done before, skipped"; return 0; fi
  echo "== $name: started $(date -u +%H:%M:%S)"
  local t0; t0=$(date +%s)
  if ! "$@"; then echo "== $name: FAILED (see $OUT/$name.log)"; return 1; fi
  local dt=$(( $(date +%s) - t0 ))
  echo "$name ${dt}s" >> "$OUT/stage_times.txt"
  touch "$OUT/.done/$name"
  echo "== $name: ${dt}s"
}

pool() {  # stages on two slots, longest first: a free slot takes the next one; fails if any fails
  local rc=0 running=0 name
  for name in "$@"; do
    if [ $running -ge 2 ]; then wait -n || rc=1; running=$((running - 1)); fi
    stage "$name" "$name" &
    running=$((running + 1))
  done
  while [ $running -gt 0 ]; do wait -n || rc=1; running=$((running - 1)); done
  return $rc
}

collect() { $LOREL collect --episodes $EPISODES --workers "$WORKERS" --seed 0 $MUG_ARGS --out "$EPS"; }
snapshot() {
  # A half-written snapshot never has a manifest; start such a folder over.
  [ -f "$SNAP/manifest.json" ] || rm -rf "$SNAP"
  $LOREL snapshot --episodes "$EPS" --out "$SNAP" > "$OUT/snapshot.json"
}
train_reward() {  # run name, step flags, extra flags
  local name=$1 args=$2; shift 2
  $LOREL reward train --snapshot "$SNAP" --out "$CK/$name" --threads "$THREADS" --resume --quiet $args "$@" \
    > "$OUT/$name.log" 2>&1
}
reward() { train_reward reward "$REWARD_ARGS" --seed 0; }
reward_s1() { train_reward reward_s1 "$REWARD_ARGS" --seed 1; }  # the second training seed
reward_s2() { train_reward reward_s2 "$REWARD_ARGS" --seed 2; }  # the third (paper scale)
reward_pm() { train_reward reward_pm "$ABL_ARGS" --no-pretrained-lm; }
reward_no_flipped() { train_reward reward_no_flipped "$NOFLIP_ARGS" --no-flipped-negatives; }
reward_no_diff() { train_reward reward_no_diff "$ABL_ARGS" --no-different-negatives; }
dynamics() {
  $LOREL dynamics train --snapshot "$SNAP" --out "$CK/dynamics" --threads "$THREADS" --resume --no-progress \
    $DYN_ARGS > "$OUT/dynamics.log" 2>&1
}
lcbc() {
  $LOREL baselines train-lcbc --snapshot "$SNAP" --out "$CK/lcbc" --threads "$THREADS" --resume --no-progress \
    $BL_ARGS > "$OUT/lcbc.log" 2>&1
}
lcrl() {
  $LOREL baselines train-lcrl --snapshot "$SNAP" --out "$CK/lcrl" --threads "$THREADS" --resume --no-progress \
    $BL_ARGS > "$OUT/lcrl.log" 2>&1
}
reward_report() { $LOREL reward report --checkpoint "$CK/reward" --out "$OUT/reward_report" --quiet > "$OUT/reward_report.log" 2>&1; }
dynamics_report() { $LOREL dynamics report --checkpoint "$CK/dynamics" --out "$OUT/dynamics_report" > "$OUT/dynamics_report.log" 2>&1; }
evaluate() {  # seed s of the evaluation plans with reward training seed s
  local REWARDS="$CK/reward $CK/reward_s1"
  [ "$SCALE" = paper ] && REWARDS="$REWARDS $CK/reward_s2"
  $LOREL evaluate --experiment all --out "$OUT/eval" --workers "$WORKERS" $EVAL_ARGS \
    --reward $REWARDS --reward-pm "$CK/reward_pm" --reward-no-flipped "$CK/reward_no_flipped" \
    --reward-no-diff "$CK/reward_no_diff" --dynamics "$CK/dynamics" --lcbc "$CK/lcbc" --lcrl "$CK/lcrl"
}

steps_report() {  # what each training got: its steps against the steps asked for, and why it stopped
  echo "== steps each model got"
  $PY scripts/steps_report.py "$CK" | tee "$OUT/steps.txt"
}

stage collect collect
stage snapshot snapshot
TRAININGS="dynamics reward reward_s1"
[ "$SCALE" = paper ] && TRAININGS="$TRAININGS reward_s2"
pool $TRAININGS reward_no_flipped reward_pm reward_no_diff lcbc lcrl
stage reward_report reward_report
stage dynamics_report dynamics_report
stage evaluate evaluate

steps_report

if [ "$SCALE" = small ]; then
  $PY scripts/collect_results.py --run "$OUT" --dest "$DEST" --scale "$SCALE"
fi
echo "== all stages done; times in $OUT/stage_times.txt"
