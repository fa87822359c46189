#!/usr/bin/env bash
# Runs every preset (outputs/sim/<preset>) and draws docs/sim_presets.png from them and
# the shipped demo.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/dist-sim scene=pmo out=outputs/sim/pmo shape.category=chair shape.seed=1
.venv/bin/dist-sim scene=sparse_depth out=outputs/sim/sparse_depth shape.category=chair shape.seed=1
.venv/bin/dist-sim scene=handheld out=outputs/sim/handheld shape.category=table shape.seed=2
.venv/bin/python -m pipeline.sim.sheet docs/sim_presets.png \
    outputs/sim/pmo outputs/sim/sparse_depth outputs/sim/handheld examples/demo
