#!/usr/bin/env bash
# Regenerates the example trajectories committed in this folder (deterministic).
set -euo pipefail
cd "$(dirname "$0")"
fbi-data rollout --hand shadow --object cube --episodes 6 --steps 100 --seed 0 --out shadow_cube.h5 --quiet
fbi-data rollout --hand shadow --object torus --episodes 4 --steps 100 --seed 1 --out shadow_torus.h5 --quiet
