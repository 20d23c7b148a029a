#!/bin/bash
# Train fmatch on several GPU nodes: one torchrun per node (srun), one process per GPU.
#   sbatch examples/slurm/train.sbatch
# Edit the #SBATCH lines, DATA and OUT for your cluster. A requeued or resubmitted job
# continues from OUT exactly (--resume).
#SBATCH --job-name=fmatch-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1          # one torchrun per node; it starts the per-GPU processes
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=16
#SBATCH --time=24:00:00
#SBATCH --signal=TERM@120            # SIGTERM 2 minutes before the time limit: the ranks stop and save
#SBATCH --requeue
#SBATCH --output=fmatch-train-%j.log

set -euo pipefail
DATA=${DATA:-$HOME/data/FAUST_r}     # a folder of meshes, or a dataset with off/
SPLIT=${SPLIT:-}                     # optional: a file of training shape names
OUT=${OUT:-$HOME/runs/faust.pt}      # on a file system every node sees
GPUS_PER_NODE=${SLURM_GPUS_ON_NODE:-4}
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)

export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
mkdir -p "$(dirname "$OUT")"
srun --kill-on-bad-exit=1 torchrun \
    --nnodes "$SLURM_NNODES" --nproc-per-node "$GPUS_PER_NODE" \
    --rdzv-backend c10d --rdzv-endpoint "$HEAD:29500" --rdzv-id "$SLURM_JOB_ID" \
    -m fmatch_cli train --device cuda --data "$DATA" ${SPLIT:+--split "$SPLIT"} \
    --steps 20000 --out "$OUT" --resume --checkpoint-every 600 --quiet
