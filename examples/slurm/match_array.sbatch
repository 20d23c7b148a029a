#!/bin/bash
# Match a long list of pairs as a SLURM job array: task I of N matches every N-th pair
# starting at the I-th (fmatch match --shard I/N, I counted from 1).
#   sbatch examples/slurm/match_array.sbatch
# All tasks write into one OUT_DIR; a pair whose map is already there is skipped, so
# resubmitting the array (or one failed task) only does what is left.
#SBATCH --job-name=fmatch-match
#SBATCH --array=1-16                 # N = 16 tasks, numbered 1..16
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
#SBATCH --output=fmatch-match-%A_%a.log

set -euo pipefail
PAIRS=${PAIRS:-$HOME/data/pairs.txt}  # 'A B' per line: paths, or names looked up in DATA
DATA=${DATA:-$HOME/data/FAUST_r/off}
OUT_DIR=${OUT_DIR:-$HOME/maps}

# I from 1, whatever the array's first index (--array=0-15 works as well)
I=$((SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN + 1))
N=$SLURM_ARRAY_TASK_COUNT

export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
fmatch match --pairs "$PAIRS" --data "$DATA" --out-dir "$OUT_DIR" \
    --shard "$I/$N" --jobs "$SLURM_CPUS_PER_TASK" --quiet
