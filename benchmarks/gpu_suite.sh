#!/usr/bin/env bash
# Everything that only a CUDA GPU can show, in one go: the device-parity tests of the Warp
# kernels and the MANO forward function, then the contact, vision, replay and learner
# benchmarks on cuda. Results go to ${OUT:-gpu_results}/ as text files.
#   bash benchmarks/gpu_suite.sh            (from the repository root, toolkit importable)
set -uo pipefail
OUT=${OUT:-gpu_results}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -m pytest -q -p no:cacheprovider tests/fbi_data/contact tests/fbi_data/vision tests/fbi_data/hands/test_mano.py \
  -k "cuda or device or parity" 2>&1 | tail -25 > "$OUT/cuda_tests.txt"
python3 benchmarks/contact_throughput.py --device cuda --frames 100000 > "$OUT/contact_bench.txt" 2>&1
python3 benchmarks/contact_throughput.py --device cuda --frames 200000 --traj examples/shadow_torus.h5 > "$OUT/contact_bench_replayed.txt" 2>&1
python3 benchmarks/vision_throughput.py --device cuda > "$OUT/vision_bench.txt" 2>&1
# replay: the CUDA default FPS (torch loop) and the block kernel, several workers sharing the GPU
python3 benchmarks/replay_throughput.py --device cuda --workers 4 8 --peer-frames 1 > "$OUT/replay_bench.txt" 2>&1
python3 benchmarks/replay_throughput.py --device cuda --workers 4 8 12 --fps-method block --peer-frames 1 > "$OUT/replay_bench_block.txt" 2>&1
# learner: the CUDA tests of the rigid fit (CUDA-graph capture included), then batch-1 latency of the
# default (rigid object flow, 20 ICP steps) and, as its peer, the same networks without the rigid object flow
python3 -m pytest -q -p no:cacheprovider tests/fbi_learn/test_rigid.py tests/fbi_learn/test_models.py \
  -k "rigid or deterministic" 2>&1 | tail -6 > "$OUT/learn_cuda_tests.txt"
python3 -m fbi_learn.cli bench "$OUT/learn_default" --make-untrained --config paper --device cuda > "$OUT/learn_bench.txt" 2>&1
python3 -c "from fbi_learn.config import make_config; make_config('paper', ['flow2tactile.rigid_object_flow=false'], model='flow2tactile').save('$OUT/no_rigid.json')"
python3 -m fbi_learn.cli bench "$OUT/learn_no_rigid" --make-untrained --config "$OUT/no_rigid.json" --device cuda > "$OUT/learn_bench_no_rigid.txt" 2>&1
tail -n 40 "$OUT"/*.txt
