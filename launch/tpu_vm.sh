#!/usr/bin/env bash
# A Cloud TPU VM slice: create, set up, run on all workers, logs, delete. Workdir on a bucket.
#   export TPU_NAME=drs-vpt ZONE=us-central2-b TYPE=v5litepod-32 REPO=https://github.com/ORG/drs_vpt_jax COMMIT=main
#   bash launch/tpu_vm.sh create
#   bash launch/tpu_vm.sh setup
#   bash launch/tpu_vm.sh run configs/mix.py:full gs://BUCKET/runs/full [--config.x=y]
#   bash launch/tpu_vm.sh logs
#   bash launch/tpu_vm.sh delete
set -euo pipefail
: "${TPU_NAME:?}" "${ZONE:?}"
ssh_all() { gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone "$ZONE" --worker=all --command "$1"; }
case "${1:?create|setup|run|logs|delete}" in
  create)
    gcloud compute tpus queued-resources create "$TPU_NAME" --node-id "$TPU_NAME" --zone "$ZONE" \
      --accelerator-type "${TYPE:?}" --runtime-version "${RUNTIME:-v2-alpha-tpuv5-lite}" ;;
  setup)
    ssh_all "git clone ${REPO:?} drs_vpt_jax 2>/dev/null || true; cd drs_vpt_jax && git fetch -q && \
      git checkout -q ${COMMIT:-main} && python3 -m venv .venv && .venv/bin/pip install -q -e '.[tpu]'" ;;
  run)
    config=${2:?config}; workdir=${3:?gs:// workdir}; shift 3
    ssh_all "cd drs_vpt_jax && nohup .venv/bin/python -m drs_vpt_jax.train --config $config \
      --workdir $workdir $* > train.log 2>&1 &" ;;
  logs)
    gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone "$ZONE" --worker=0 --command "tail -n 50 drs_vpt_jax/train.log" ;;
  delete)
    gcloud compute tpus queued-resources delete "$TPU_NAME" --zone "$ZONE" --force --quiet ;;
  *) echo "unknown command $1" >&2; exit 2 ;;
esac
