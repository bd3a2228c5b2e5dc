#!/usr/bin/env bash
# Ahead-of-time TPU compiles of the `full` train step (and the Registrar on one chip) for the
# topologies of benchmarks/RESULTS.md, one process per program, each stopped once XLA has
# assigned HBM (--assignment_only: whether it fits, in minutes). JSON per run in $OUT.
#   bash benchmarks/aot_sweep.sh [OUT=out/aot]
set -uo pipefail
OUT=${1:-out/aot}
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
run() {  # name, then aot flags
  local name=$1; shift
  echo "== $name: $*"
  "$PY" -m drs_vpt_jax.aot --config configs/mix.py:full --assignment_only --json "$OUT/$name.json" \
    "$@" 2>"$OUT/$name.stderr" | grep -E "^(v[0-9]|program|train|registrar)"
}
run v5e_registrar --topology v5e:2x4 --programs registrar
run v5e_b2 --topology v5e:2x4 --programs train --batch 2
run v5e_b2_full --topology v5e:2x4 --programs train --batch 2 --config.model.overrides.trunk.remat=full
run v5p_b1 --topology v5p:2x2x1 --config.mesh.fsdp=4 --programs train --batch 1
run v6e_b1 --topology v6e:2x4 --programs train --batch 1
run v4_b1 --topology v4:2x2x1 --programs train --batch 1
run v5e16_b1 --topology v5e:4x4 --programs train --batch 1
run v5p_b4 --topology v5p:2x2x1 --config.mesh.fsdp=4 --programs train --batch 4
