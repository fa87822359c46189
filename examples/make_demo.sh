#!/usr/bin/env bash
# Regenerates examples/demo: a handheld video of an armchair (not among the chairs the
# priors train on), poses hidden, intrinsics, masks and gt/ given. Deterministic.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/dist-sim scene=demo out=examples/demo shape.analytic=armchair
