#!/usr/bin/env bash
# Render launch/k8s/jobset.yaml with your variables, check them, and apply it (or print it with DRY_RUN=1).
#
# TPU (v5p-32 = 4 hosts x 4 chips):
#   export JOB_NAME=mvlad-s1 IMAGE=us-docker.pkg.dev/my-project/mvlad/mvlad:latest NUM_HOSTS=4 \
#     NODE_SELECTOR_KEY=cloud.google.com/gke-tpu-accelerator NODE_SELECTOR_VALUE=tpu-v5p-slice \
#     ACCELERATOR_RESOURCE=google.com/tpu ACCELERATORS_PER_HOST=4 \
#     BUCKET=my-bucket SERVICE_ACCOUNT=mvlad-ksa CONFIG=configs/llada8b.py:stage1 WORKDIR=/gcs/my-bucket/mvlad/stage1
#   launch/k8s.sh
# Every pod mounts BUCKET at /gcs/BUCKET (GCS FUSE CSI driver; SERVICE_ACCOUNT is a Kubernetes service account with
# access to the bucket); mvlad_jax reads and writes local paths, so WORKDIR and the data paths are under /gcs/BUCKET.
# GPU (2 nodes x 8 H100): NODE_SELECTOR_KEY=cloud.google.com/gke-accelerator NODE_SELECTOR_VALUE=nvidia-h100-80gb
#   ACCELERATOR_RESOURCE=nvidia.com/gpu ACCELERATORS_PER_HOST=8 NUM_HOSTS=2 (one process per node, all its GPUs).
# The image is this repository with `make install` run in /app and the venv's bin on PATH.
set -euo pipefail
source "$(dirname "$0")/common.sh"
need_var JOB_NAME IMAGE NUM_HOSTS NODE_SELECTOR_KEY NODE_SELECTOR_VALUE ACCELERATOR_RESOURCE ACCELERATORS_PER_HOST \
  CONFIG WORKDIR BUCKET SERVICE_ACCOUNT
need_config "$CONFIG"
need_shared_path WORKDIR "$WORKDIR"
[[ "$NUM_HOSTS" =~ ^[1-9][0-9]*$ ]] || die "NUM_HOSTS must be a positive integer (got $NUM_HOSTS)"
[[ "$ACCELERATORS_PER_HOST" =~ ^[1-9][0-9]*$ ]] || die "ACCELERATORS_PER_HOST must be a positive integer"
[[ "$JOB_NAME" =~ ^[a-z0-9]([-a-z0-9]*[a-z0-9])?$ ]] || die "JOB_NAME must be a DNS label (got $JOB_NAME)"
export EXTRA_ARGS=${EXTRA_ARGS:-}
# Substitute only our variables; $JOB_COMPLETION_INDEX stays for the pod's shell.
rendered=$(python3 - "$(dirname "$0")/k8s/jobset.yaml" <<'PY'
import os, re, sys
names = ["JOB_NAME", "IMAGE", "NUM_HOSTS", "NODE_SELECTOR_KEY", "NODE_SELECTOR_VALUE", "ACCELERATOR_RESOURCE",
         "ACCELERATORS_PER_HOST", "CONFIG", "WORKDIR", "EXTRA_ARGS", "BUCKET", "SERVICE_ACCOUNT"]
text = open(sys.argv[1]).read()
print(re.sub(r"\$\{(" + "|".join(names) + r")\}", lambda m: os.environ[m.group(1)], text), end="")
PY
)
if [ "${DRY_RUN:-0}" = 1 ]; then printf '%s\n' "$rendered"; exit 0; fi
need_cmd kubectl
printf '%s\n' "$rendered" | kubectl apply -f -
