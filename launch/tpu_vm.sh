#!/usr/bin/env bash
# Cloud TPU VM, multi-host: create a slice, install mvlad_jax on every worker, train, stop, delete.
#
#   export PROJECT=my-project ZONE=us-east5-a TPU_NAME=mvlad ACCELERATOR_TYPE=v5p-32 RUNTIME_VERSION=v2-alpha-tpuv5
#   export CONFIG=configs/llada8b_stage1.py WORKDIR=gs://my-bucket/mvlad/stage1
#   export EXTRA_ARGS="--config.data.prepared_dir=gs://my-bucket/nuscenes_prepared --config.train.init_checkpoint=gs://my-bucket/llada8b"
#   launch/tpu_vm.sh create && launch/tpu_vm.sh install && launch/tpu_vm.sh run
#   launch/tpu_vm.sh stop      # or delete
#
# jax.distributed is auto-detected on every worker (mvlad_jax/train/distributed.py); checkpoints (orbax) go to
# WORKDIR on GCS; `run` is re-runnable: `mvlad train` resumes from the latest checkpoint in WORKDIR.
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
  run)
    need_var CONFIG WORKDIR
    need_config "$CONFIG"
    case "$WORKDIR" in gs://*) ;; *) die "WORKDIR must be a gs:// path that every worker can reach (got $WORKDIR)";; esac
    "${tpu[@]}" ssh "$TPU_NAME" --worker=all --command \
      "cd $remote_dir && .venv/bin/mvlad train --config $CONFIG --workdir $WORKDIR ${EXTRA_ARGS:-}" ;;
  stop) "${tpu[@]}" stop "$TPU_NAME" ;;
  delete) "${tpu[@]}" delete "$TPU_NAME" --quiet ;;
  *) die "usage: $0 create|install|run|stop|delete" ;;
esac
