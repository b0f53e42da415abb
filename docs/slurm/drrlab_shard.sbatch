#!/usr/bin/env bash
# One task of a drrlab job array: shard I of N, with I = SLURM_ARRAY_TASK_ID and N = SLURM_ARRAY_TASK_COUNT
# (sbatch --array=0-(N-1)). Submit through submit.sh, which also queues the merge; by hand:
#   sbatch --array=0-7 drrlab_shard.sbatch transgraph SCENE.json OUT.tg    # shard files OUT.tg.shard-I-of-N
#   sbatch --array=0-7 drrlab_shard.sbatch drr SCENE.json                  # the per-pose EXR files of the poses
# DRRLAB names the executable (default: drrlab on PATH). Each task uses the CPUs Slurm gives it.
#SBATCH --job-name=drrlab-shard
#SBATCH --output=drrlab-shard-%A_%a.out
set -euo pipefail
: "${SLURM_ARRAY_TASK_ID:?not a job-array task (submit with sbatch --array=0-N-1)}"
: "${SLURM_ARRAY_TASK_COUNT:?not a job-array task (submit with sbatch --array=0-N-1)}"
DRRLAB=${DRRLAB:-drrlab}
shard="${SLURM_ARRAY_TASK_ID}/${SLURM_ARRAY_TASK_COUNT}"
threads=${SLURM_CPUS_PER_TASK:-0}
mode=${1:?usage: drrlab_shard.sbatch transgraph SCENE OUT | drr SCENE [drr options]}
shift
case "$mode" in
  transgraph)
    scene=${1:?SCENE}
    out=${2:?OUT}
    exec "$DRRLAB" -q --threads "$threads" transgraph build "$scene" \
      --out "$out.shard-${SLURM_ARRAY_TASK_ID}-of-${SLURM_ARRAY_TASK_COUNT}" --shard "$shard"
    ;;
  drr)
    scene=${1:?SCENE}
    shift
    exec "$DRRLAB" -q --threads "$threads" drr "$scene" --shard "$shard" "$@"
    ;;
  *)
    echo "drrlab_shard.sbatch: unknown mode \"$mode\" (transgraph or drr)" >&2
    exit 2
    ;;
esac
