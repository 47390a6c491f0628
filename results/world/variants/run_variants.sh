#!/bin/bash
# The world variants tried while fixing world v2, each scored by `swarm-eval oracle` on the R, label and
# persistence rows (no method, no stage 0). Every variant is world v2 (the paper preset) with the
# point-mass overrides shown; F is v2 itself. Usage: bash results/world/variants/run_variants.sh [SCRATCH]
set -euo pipefail
scratch=${1:-/tmp/world_variants}
out=$(cd "$(dirname "$0")" && pwd)
run() {
  name=$1; shift
  rm -rf "$scratch/$name"
  swarm-data --preset paper --out "$scratch/$name" -q "$@"
  swarm-eval oracle --data "$scratch/$name" --out "$out/$name" -q \
      --rows constant persistence_t2 persistence_t4 paper_R paper_y_t cv_R
}
slow=(--pointmass v_ref=0.1 --pointmass 'regime_switches=[1,3]')
run A --pointmass layout_spacing=0.07 --pointmass task_switch_prob=0.7
run B --pointmass layout_spacing=0.07
run C --pointmass layout_spacing=0.12 --pointmass task_switch_prob=0.7
run D "${slow[@]}" --pointmass layout_spacing=0.07 --pointmass task_switch_prob=0.5
run E --pointmass layout_spacing=0.12
run F
run G --pointmass layout_spacing=0.12 --pointmass 'layout_weights=[0.25,0.25,0.25,0.25]'
run H --pointmass 'layout_weights=[0.1,0.1,0.1,0.7]'
run I --pointmass 'regime_switches=[6,9]'
run J --pointmass 'regime_switches=[8,12]' --pointmass regime_min_gap=10
