#!/usr/bin/env bash
# Everything that only a CUDA GPU can show, in parts that each fit one device call:
#   bash benchmarks/gpu_suite.sh tests     the CUDA parity tests (Warp kernels, batched replay, MANO, rigid fit)
#   bash benchmarks/gpu_suite.sh replay    vision, contact and end-to-end replay throughput over batch sizes
#   bash benchmarks/gpu_suite.sh learn     training steps per second (tiny / default / paper; paper with each of
#                                          train.cuda_graph=true, train.precision=tf32 / bf16 and train.compile=true)
#                                          and batch-1 latency
#   bash benchmarks/gpu_suite.sh all       the three in turn
# From the repository root, toolkit importable. Results go to ${OUT:-gpu_results}/ as text files.
set -uo pipefail
OUT=${OUT:-gpu_results}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
part=${1:-all}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"

if [[ $part == tests || $part == all ]]; then
  python3 -m pytest -q -p no:cacheprovider -k cuda -rs \
    tests/fbi_data/contact tests/fbi_data/vision tests/fbi_data/hands/test_mano.py tests/fbi_data/test_replay_batch.py \
    tests/fbi_learn/test_rigid.py tests/fbi_learn/test_object_goal.py tests/fbi_learn/test_pipeline.py tests/fbi_learn/test_models.py tests/fbi_learn/test_train.py \
    tests/fbi_learn/test_step.py 2>&1 | tee "$OUT/cuda_tests.txt" | tail -15
fi

if [[ $part == replay || $part == all ]]; then
  python3 benchmarks/vision_throughput.py --device cuda --frames 8192 2>&1 | tee "$OUT/vision_bench.txt" | tail -20
  python3 benchmarks/contact_throughput.py --device cuda --frames 100000 2>&1 | tee "$OUT/contact_bench.txt" | tail -12
  # issue 20's goal: one process, many episodes per launch, Zarr written
  python3 benchmarks/replay_throughput.py --device cuda --episodes 400 --workers 1 --batch-frames 1 1024 8192 \
    --peer-frames 1 2>&1 | tee "$OUT/replay_bench.txt" | tail -25
fi

if [[ $part == learn || $part == all ]]; then
  # issue 19's goal: the paper preset at >= 20 steps/s
  python3 benchmarks/train_step.py --device cuda --presets tiny,default,paper --threads 0 --work "$OUT/train_work" --trace "$OUT/train_trace" \
    2>&1 | tee "$OUT/train_step.txt" | tail -20
  # the GPU switches of the paper preset, each against the fp32 rows above (train.precision, train.compile)
  for set in train.cuda_graph=true train.precision=tf32 train.precision=bf16 train.compile=true; do
    python3 benchmarks/train_step.py --device cuda --presets paper --threads 0 --work "$OUT/train_work" --set "$set" \
      2>&1 | tee "$OUT/train_step_${set//[.=]/_}.txt" | tail -8
  done
  python3 -m fbi_learn.cli bench "$OUT/learn_default" --make-untrained --config paper --device cuda \
    2>&1 | tee "$OUT/learn_bench.txt" | tail -10
  python3 benchmarks/search_attention.py --device cuda 2>&1 | tee "$OUT/search_attention.txt" | tail -5
fi
