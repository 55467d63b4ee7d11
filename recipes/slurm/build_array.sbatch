#!/bin/bash
# One workbench build spread over a Slurm job array: task i builds shards i, i+N, i+2N, ... of the plan;
# the last task to finish merges them and writes manifest.json. The result is byte-identical to a build
# on one machine with the same arguments (and the same workers=). OUT must be on a file system that every
# node sees (shards are exchanged through it).
#
# Submit (N tasks: --array=0-(N-1); the builder reads SLURM_ARRAY_TASK_COUNT / SLURM_ARRAY_TASK_ID):
#
#   sbatch --array=0-15 recipes/slurm/build_array.sbatch instruct \
#       --spec datasets/nuscenes-trainval.yaml --out /shared/data/instruct box_format=qwen2.5-vl
#   sbatch --array=0-7 recipes/slurm/build_array.sbatch contrastive \
#       --spec datasets/carla.yaml --mix datasets/nuscenes-trainval.yaml --out /shared/data/contrastive
#   sbatch --array=0-7 recipes/slurm/build_array.sbatch memory \
#       --source native --input /shared/runs/collect --out /shared/data/memory --fewshot --reflection
#
# If the merging task died (or the array was cut short), rerun the failed indices with the same command
# (finished shards are kept), or merge explicitly once every shard is there:
#
#   sbatch --dependency=afterany:JOBID --wrap "workbench build memory --source native \
#       --input /shared/runs/collect --out /shared/data/memory --fewshot --reflection --finalize"
#
# Every task must get exactly the same builder arguments (they are fingerprinted; a task with other
# arguments is refused instead of mixing shards).
#SBATCH --job-name=workbench-build
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=08:00:00
#SBATCH --output=%x-%A_%a.out

set -euo pipefail
if [ $# -lt 1 ]; then
    echo "usage: sbatch --array=0-(N-1) $0 instruct|contrastive|memory BUILD_ARGS..." >&2
    exit 2
fi
builder=$1
shift
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
# One process per task; its worker processes use the task's cores. workers= is recorded in config.yaml,
# so a one-machine build to compare bytes with must use the same value.
srun --ntasks=1 workbench build "$builder" "$@" "workers=${SLURM_CPUS_PER_TASK:-1}"
