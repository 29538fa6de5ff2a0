#!/usr/bin/env bash
# SLURM, multi-node GPU: one process per GPU; jax.distributed reads the SLURM_* environment (auto-detected).
#
#   CONFIG=configs/llada8b.py:stage1 WORKDIR=/shared/mvlad/stage1 sbatch --nodes=2 launch/slurm_gpu.sbatch
#   (extra flags: EXTRA_ARGS="--config.train.init_checkpoint=/shared/llada8b" ...)
#
# Submit from the repository root on a shared filesystem with `make install` done there (the .venv is used on every
# node). The paper's setup is 4 x H100 on one node: `sbatch --nodes=1 --gpus-per-node=4 --ntasks-per-node=4 ...`
# with CONFIG=configs/llada8b.py:stage1.
#SBATCH --job-name=mvlad
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --output=mvlad-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-$(pwd)}"
source launch/common.sh

need_var CONFIG WORKDIR
need_config "$CONFIG"
[ -x .venv/bin/mvlad ] || die "no .venv here: run 'make install' in $(pwd) on the shared filesystem first"
[ -n "${SLURM_JOB_ID:-}" ] || die "run this with sbatch (SLURM_JOB_ID is not set)"

# Each task sees its own GPU; XLA should not grab all GPU memory of a shared node up front.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}
srun --kill-on-bad-exit=1 bash -c 'export CUDA_VISIBLE_DEVICES=$SLURM_LOCALID; exec .venv/bin/mvlad train \
  --config "$CONFIG" --workdir "$WORKDIR" ${EXTRA_ARGS:-}'
