#!/usr/bin/env bash
# Flow2Tactile quality on held-out episodes of a replayed dataset (issue #6): makes (or takes) a
# store of scripted Shadow Hand + cube rollouts (or, with --ppo CHECKPOINT, of a PPO agent's
# demonstrations run to the end of each episode), fits Flow2Tactile (with the jointly trained
# PC->Tactile baseline), then prints `fbi-learn eval`'s table: vision-only Flow2Tactile, the
# GT-flow oracle and PC->Tactile at the fixed threshold and at the thresholds chosen on the
# training episodes, nearest neighbour and all-zero. About 6 minutes on an H100 with the defaults.
#   bash benchmarks/flow2tactile_quality.sh OUT_DIR [--device cuda|cpu] [--data STORE.zarr]
#        [--ppo pipelines/checkpoints/inhand-reorient] [--episodes 40] [--steps 1200] [--seed 0]
#        [--config PRESET_OR_JSON] [--set KEY=VALUE ...]
# From the repository root, toolkit importable. CPU smoke run (tens of minutes on 2 cores):
#   bash benchmarks/flow2tactile_quality.sh /tmp/f2t_cpu --device cpu --config tiny --steps 400 \
#        --set train.batch_size=8
set -euo pipefail
if [[ $# -lt 1 || $1 == -* ]]; then
  sed -n '7,11p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
OUT=$1
shift
DEVICE=cuda DATA="" PPO="" EPISODES=40 STEPS=1200 SEED=0
FIT_ARGS=()
while [[ $# -gt 0 ]]; do
  case $1 in
    --device) DEVICE=$2; shift 2 ;;
    --data) DATA=$2; shift 2 ;;
    --ppo) PPO=$2; shift 2 ;;
    --episodes) EPISODES=$2; shift 2 ;;
    --steps) STEPS=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --config) FIT_ARGS+=(--config "$2"); shift 2 ;;
    --set) FIT_ARGS+=(--set "$2"); shift 2 ;;
    *) echo "flow2tactile_quality.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
mkdir -p "$OUT"
t0=$SECONDS
if [[ -z $DATA ]]; then
  DATA=$OUT/replay.zarr
  if [[ ! -e $DATA/meta/episode_ends ]]; then
    if [[ -n $PPO ]]; then  # the agent's episodes to their 100th step (they end at a drop only)
      python3 "$(dirname "$0")/../pipelines/collect.py" --checkpoint "$PPO" --episodes "$EPISODES" --out "$OUT/rl.h5" --no-progress \
        --env-options "$(python3 -c 'import json, sys; o = json.load(open(sys.argv[1]))["args"]["env_options"]
o["terminate_on_success"] = False; print(json.dumps(o))' "$PPO/config.json")"
    else  # the store of the first measurements: 100-frame scripted episodes, seed 100
      python3 -m fbi_data.cli rollout --episodes "$EPISODES" --steps 100 --seed 100 --out "$OUT/rl.h5" --quiet
    fi
    python3 -m fbi_data.cli replay --traj "$OUT/rl.h5" --out "$DATA" --device "$DEVICE" --overwrite --quiet \
      2>&1 | { grep -v '^Module ' || true; } | tee "$OUT/replay.txt"
  fi
fi
t_data=$SECONDS
rm -rf "$OUT/run"
# pos_weight 20: contact is on 2 to 5 % of keypoint-frames; later --set arguments override it
python3 -m fbi_learn.cli fit --data "$DATA" --model flow2tactile --out "$OUT/run" --device "$DEVICE" --seed "$SEED" \
  --set flow2tactile.pos_weight=20 --set train.steps="$STEPS" --set train.val_every=$((STEPS / 4 > 0 ? STEPS / 4 : 1)) \
  ${FIT_ARGS[@]+"${FIT_ARGS[@]}"} --no-progress
t_fit=$SECONDS
python3 -m fbi_learn.cli eval "$OUT/run" --device "$DEVICE" | tee "$OUT/eval.txt"
if [[ -e $OUT/run/calibration.json ]]; then
  python3 - "$OUT/run/calibration.json" <<'EOF' | tee -a "$OUT/eval.txt"
import json, sys
cal = json.load(open(sys.argv[1]))
print("thresholds chosen on the training episodes (F1 there): "
      + ", ".join(f"{s} {cal['threshold'][s]:.3g} ({cal['f1'][s]:.3f})" for s in cal["threshold"]))
EOF
fi
echo "wall: data $((t_data - t0)) s, fit $((t_fit - t_data)) s, eval $((SECONDS - t_fit)) s; device $DEVICE" \
  | tee -a "$OUT/eval.txt"
