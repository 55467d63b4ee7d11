#!/bin/bash
# sbatch recipes/slurm/train_multinode.sbatch recipes/fast_llm_qwen15_1p8b_lora.yaml model.path=/models/Qwen1.5-1.8B-Chat data.dataset=data/memory/sft
# Multi-node LoRA SFT: one task per node; each task starts `accelerate launch` (LAUNCHER=accelerate, default)
# or `torchrun` (LAUNCHER=torchrun) for the node's GPUs, with a c10d rendezvous on the first node.
# The recipe's global batch is kept: gradient accumulation = global_batch_size / (per-device batch x all GPUs).
#SBATCH --job-name=fast-llm-sft
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=04:00:00
#SBATCH --output=logs/%x-%j.out
set -euo pipefail

RECIPE=${1:?usage: sbatch train_multinode.sbatch RECIPE.yaml [key=value ...]}
shift
GPUS_PER_NODE=${GPUS_PER_NODE:-8}
LAUNCHER=${LAUNCHER:-accelerate}
ACCEL_CONFIG=${ACCEL_CONFIG:-recipes/accelerate/ddp.yaml}   # or zero2.yaml / zero3.yaml / fsdp.yaml

# Rendezvous: the first node of the allocation hosts it.
export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export MASTER_PORT=${MASTER_PORT:-29500}
export NNODES=$SLURM_NNODES
export WORLD_SIZE=$((NNODES * GPUS_PER_NODE))
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1   # model.path is a local download; nothing is fetched
mkdir -p logs

if [ "$LAUNCHER" = torchrun ]; then
  srun --kill-on-bad-exit=1 bash -c "torchrun --nnodes $NNODES --nproc_per_node $GPUS_PER_NODE \
    --node_rank \$SLURM_NODEID --rdzv_id $SLURM_JOB_ID --rdzv_backend c10d \
    --rdzv_endpoint $MASTER_ADDR:$MASTER_PORT -m workbench.cli train $RECIPE $*"
else
  srun --kill-on-bad-exit=1 bash -c "accelerate launch --config_file $ACCEL_CONFIG \
    --num_machines $NNODES --num_processes $WORLD_SIZE --machine_rank \$SLURM_NODEID \
    --main_process_ip $MASTER_ADDR --main_process_port $MASTER_PORT --rdzv_backend c10d \
    -m workbench.cli train $RECIPE $*"
fi
