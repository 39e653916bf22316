#!/usr/bin/env bash
# The GPU environment path on one CUDA GPU: env steps/s of the CPU env and of the MuJoCo Warp env at
# N = 1, 64, 1024, 4096 worlds (with the Warp env's set-up split into its parts); PPO on inhand-push with
# 4096 Warp worlds (a checkpoint every 5 iterations) and, as its peer, PPO on the CPU vector env (16 envs,
# one process each); then the Warp checkpoint's success rates on the CPU env (pipelines/evaluate.py).
#   bash benchmarks/gpu_env.sh OUTDIR [throughput|ppo|all]   (repository root; default all)
# Caps (seconds; each above the set-up they cover: a cold Warp kernel cache costs minutes on the first Warp env,
# a warm one seconds): ENV_TIMEOUT=480 for the throughput table, PPO_TIMEOUT=240 (PPO_STEPS=8000000) for the
# Warp PPO, CPU_PPO_TIMEOUT=120 for the CPU PPO. The kernel cache is ~/.cache/warp (WARP_CACHE_PATH moves it):
# within one machine's life a second run finds it warm.
# Needs, besides the toolkit's own dependencies: mujoco_warp 4.0.0 and warp-lang >= 1.15; at import
# mujoco_warp needs only warp-lang, mujoco and numpy (absl-py and etils are in its metadata but used by
# its CLI tools only).
set -uo pipefail
OUT=${1:?usage: bash benchmarks/gpu_env.sh OUTDIR [throughput|ppo|all]}
part=${2:-all}
STEPS=${PPO_STEPS:-8000000}
mkdir -p "$OUT"
export OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import torch, warp, mujoco, mujoco_warp; print('torch', torch.__version__, 'warp', warp.__version__, 'mujoco', mujoco.__version__, 'mujoco_warp', mujoco_warp.__version__)" | tee -a "$OUT/gpu.txt"
if [[ $part == throughput || $part == all ]]; then
  # 1. throughput; the first Warp env compiles the kernels into the cache, which the later ones and PPO reuse
  timeout "${ENV_TIMEOUT:-480}" python3 benchmarks/env_throughput.py --device cuda --worlds 1 64 1024 4096 --steps 100 \
    2>&1 | tee "$OUT/env_throughput.txt"
fi
if [[ $part == ppo || $part == all ]]; then
  # 2. PPO on 4096 Warp worlds: 65536 env steps per iteration, 4 minibatches x 5 epochs
  timeout "${PPO_TIMEOUT:-240}" python3 pipelines/ppo_train.py --env inhand-push --backend warp --device cuda --num-envs 4096 \
    --num-steps 16 --minibatch-size 16384 --total-steps "$STEPS" --save-every 5 --run-dir "$OUT/ppo_push" \
    --no-progress > "$OUT/ppo.txt" 2>&1
  echo "ppo exit $? (124: stopped at the PPO_TIMEOUT cap; the last checkpoint is in $OUT/ppo_push)" >> "$OUT/ppo.txt"
  # 3. the peer: PPO on the CPU vector env, 16 envs in their own processes, the trainer's defaults otherwise
  timeout "${CPU_PPO_TIMEOUT:-120}" python3 pipelines/ppo_train.py --env inhand-push --backend cpu --vector async \
    --num-envs 16 --total-steps 200000 --save-every 1000 --run-dir "$OUT/ppo_push_cpu" --no-progress \
    > "$OUT/ppo_cpu.txt" 2>&1
  echo "cpu ppo exit $?" >> "$OUT/ppo_cpu.txt"
  # 4. success of the Warp checkpoint on the CPU env (mean and sampled actions)
  timeout 60 python3 pipelines/evaluate.py --checkpoint "$OUT/ppo_push" --episodes 20 --no-baselines \
    --json "$OUT/eval.json" > "$OUT/eval.txt" 2>&1
  tail -n 3 "$OUT/ppo_push/progress.csv" "$OUT/ppo_push_cpu/progress.csv" "$OUT/ppo.txt" "$OUT/ppo_cpu.txt"
  cat "$OUT/eval.txt"
fi
