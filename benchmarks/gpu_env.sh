#!/usr/bin/env bash
# The GPU environment path on one CUDA GPU, under 8 minutes wall: env steps/s of the CPU env and
# of the MuJoCo Warp env at N = 1, 64, 1024, 4096 worlds; PPO on inhand-push with 4096 Warp worlds
# (a checkpoint every 5 iterations, stopped at 4 min at the latest); then the checkpoint's success
# rates on the CPU env (pipelines/evaluate.py, 3 seeds x 20 episodes, CPU MuJoCo as replay uses).
#   bash benchmarks/gpu_env.sh OUTDIR   (repository root; PPO_STEPS=8000000, PPO_TIMEOUT=240 s by default)
# Needs, besides the toolkit's own dependencies: mujoco_warp 4.0.0 and warp-lang >= 1.15 (1.19.0
# here); at import mujoco_warp needs only warp-lang, mujoco and numpy (absl-py and etils are in
# its metadata but used by its CLI tools only).
set -uo pipefail
OUT=${1:?usage: bash benchmarks/gpu_env.sh OUTDIR}
STEPS=${PPO_STEPS:-8000000}
mkdir -p "$OUT"
export OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import torch, warp, mujoco, mujoco_warp; print('torch', torch.__version__, 'warp', warp.__version__, 'mujoco', mujoco.__version__, 'mujoco_warp', mujoco_warp.__version__)" | tee -a "$OUT/gpu.txt"
# 1. throughput; the first Warp env compiles the kernels into ~/.cache/warp, which PPO then reuses
timeout 180 python3 benchmarks/env_throughput.py --device cuda --worlds 1 64 1024 4096 --steps 100 \
  > "$OUT/env_throughput.txt" 2>&1
# 2. PPO on 4096 worlds: 65536 env steps per iteration, 4 minibatches x 5 epochs
timeout "${PPO_TIMEOUT:-240}" python3 pipelines/ppo_train.py --env inhand-push --backend warp --device cuda --num-envs 4096 \
  --num-steps 16 --minibatch-size 16384 --total-steps "$STEPS" --save-every 5 --run-dir "$OUT/ppo_push" \
  --no-progress > "$OUT/ppo.txt" 2>&1
echo "ppo exit $? (124: stopped at the PPO_TIMEOUT cap; the last checkpoint is in $OUT/ppo_push)" >> "$OUT/ppo.txt"
# 3. success of that checkpoint on the CPU env (mean and sampled actions)
timeout 60 python3 pipelines/evaluate.py --checkpoint "$OUT/ppo_push" --episodes 20 --no-baselines \
  --json "$OUT/eval.json" > "$OUT/eval.txt" 2>&1
cat "$OUT/env_throughput.txt"
tail -n 3 "$OUT/ppo_push/progress.csv" "$OUT/ppo.txt"
cat "$OUT/eval.txt"
