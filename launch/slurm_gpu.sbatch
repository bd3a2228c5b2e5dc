#!/usr/bin/env bash
# One process per GPU on N nodes; JAX reads rank and local device from the SLURM variables.
#   sbatch --nodes=4 launch/slurm_gpu.sbatch configs/mix.py:full /shared/runs/drs_vpt_full [--config.x=y]
#SBATCH --job-name=drs_vpt
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=72:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail
config=${1:?config}; workdir=${2:?workdir on a shared filesystem}; shift 2
# Starting points from MaxText's GPU recipes; tune per JAX version and cluster.
export XLA_FLAGS="--xla_gpu_enable_latency_hiding_scheduler=true ${XLA_FLAGS:-}"
export NCCL_DEBUG=${NCCL_DEBUG:-WARN}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}
# Optional container (pyxis/enroot): add --container-image=... --container-mounts=... to srun.
srun --kill-on-bad-exit=1 python -m drs_vpt_jax.train --config "$config" --workdir "$workdir" "$@"
