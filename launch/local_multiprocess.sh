#!/usr/bin/env bash
# N CPU processes on this machine, joined by jax.distributed (gloo), each training on its shard.
#   bash launch/local_multiprocess.sh 2 out/train_mp --config configs/mix.py:synthetic [--config.x=y]
# Logs: WORKDIR/process_K.log. Exits non-zero if any process fails.
set -euo pipefail
n=${1:?number of processes}; workdir=${2:?workdir}; shift 2
port=${PORT:-$((20000 + RANDOM % 20000))}
mkdir -p "$workdir"
pids=()
for ((k = 0; k < n; k++)); do
  JAX_PLATFORMS=cpu JAX_COORDINATOR_ADDRESS="127.0.0.1:$port" JAX_NUM_PROCESSES="$n" \
    JAX_PROCESS_ID="$k" ${PYTHON:-.venv/bin/python} -m drs_vpt_jax.train --workdir "$workdir" "$@" \
    >"$workdir/process_$k.log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
tail -n 12 "$workdir/process_0.log"
exit $status
