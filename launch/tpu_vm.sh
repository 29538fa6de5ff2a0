#!/usr/bin/env bash
# Cloud TPU VM, multi-host: create a slice, install mvlad_jax on every worker, mount a bucket, train, evaluate, stop.
#
#   export PROJECT=my-project ZONE=us-east5-a TPU_NAME=mvlad ACCELERATOR_TYPE=v5p-32 RUNTIME_VERSION=v2-alpha-tpuv5
#   export BUCKET=my-bucket   # mounted at /gcs/my-bucket on every worker by `mount` (gcsfuse)
#   export CONFIG=configs/llada8b.py:stage1 WORKDIR=/gcs/my-bucket/mvlad/stage1
#   export EXTRA_ARGS="--config.data.prepared_dir=/gcs/my-bucket/nuscenes_prepared --config.train.init_checkpoint=/gcs/my-bucket/llada8b"
#   launch/tpu_vm.sh create && launch/tpu_vm.sh install && launch/tpu_vm.sh mount && launch/tpu_vm.sh run
#   CHECKPOINT=$WORKDIR OUT=/gcs/my-bucket/mvlad/stage1/eval/metrics.json launch/tpu_vm.sh evaluate
#   launch/tpu_vm.sh stop      # or delete
#
# jax.distributed is auto-detected on every worker (mvlad_jax/train/distributed.py). mvlad_jax reads and writes
# local paths (it refuses gs:// URLs), so every path is one that all workers see: the gcsfuse mount or a Filestore
# share. `run` is re-runnable: `mvlad train` resumes from the latest checkpoint in WORKDIR.
set -euo pipefail
source "$(dirname "$0")/common.sh"

action=${1:-}
need_var PROJECT ZONE TPU_NAME
need_cmd gcloud
tpu=(gcloud compute tpus tpu-vm --project "$PROJECT" --zone "$ZONE")
remote_dir=${REMOTE_DIR:-mvlad_jax}

case "$action" in
  create)
    need_var ACCELERATOR_TYPE RUNTIME_VERSION
    "${tpu[@]}" create "$TPU_NAME" --accelerator-type "$ACCELERATOR_TYPE" --version "$RUNTIME_VERSION" ;;
  install)
    # Copy this checkout (not a remote clone: what runs is what you have here) to every worker, then install.
    tarball=$(mktemp --suffix=.tar.gz)
    git -C "$REPO_DIR" archive --format=tar.gz -o "$tarball" HEAD
    "${tpu[@]}" scp "$tarball" "$TPU_NAME:~/mvlad_jax.tar.gz" --worker=all
    "${tpu[@]}" ssh "$TPU_NAME" --worker=all --command "set -e; mkdir -p $remote_dir; tar -xzf mvlad_jax.tar.gz -C $remote_dir; \
      cd $remote_dir; python3 -m venv .venv; .venv/bin/pip install -q -e '.[tpu]' 'jax[tpu]==0.10.2'; \
      .venv/bin/pip install -q --no-deps nuscenes-devkit==1.2.0"
    rm -f "$tarball" ;;
  mount)
    need_var BUCKET
    "${tpu[@]}" ssh "$TPU_NAME" --worker=all --command "set -e; command -v gcsfuse >/dev/null || \
      { echo 'error: gcsfuse is not installed on this worker (see cloud.google.com/storage/docs/gcsfuse-install)' >&2; exit 2; }; \
      sudo mkdir -p /gcs/$BUCKET; sudo chown \$(id -u):\$(id -g) /gcs/$BUCKET; \
      mountpoint -q /gcs/$BUCKET || gcsfuse --implicit-dirs $BUCKET /gcs/$BUCKET" ;;
  run)
    need_var CONFIG WORKDIR
    need_config "$CONFIG"
    need_shared_path WORKDIR "$WORKDIR"
    "${tpu[@]}" ssh "$TPU_NAME" --worker=all --command \
      "cd $remote_dir && .venv/bin/mvlad train --config $CONFIG --workdir $WORKDIR ${EXTRA_ARGS:-}" ;;
  evaluate)
    # Every worker decodes its shard of the split; worker 0 writes OUT (and the predictions beside it).
    need_var CONFIG CHECKPOINT OUT
    need_config "$CONFIG"
    need_shared_path CHECKPOINT "$CHECKPOINT"
    need_shared_path OUT "$OUT"
    "${tpu[@]}" ssh "$TPU_NAME" --worker=all --command \
      "cd $remote_dir && .venv/bin/mvlad evaluate --config $CONFIG --checkpoint $CHECKPOINT --out $OUT ${EXTRA_ARGS:-}" ;;
  stop) "${tpu[@]}" stop "$TPU_NAME" ;;
  delete) "${tpu[@]}" delete "$TPU_NAME" --quiet ;;
  *) die "usage: $0 create|install|mount|run|evaluate|stop|delete" ;;
esac
