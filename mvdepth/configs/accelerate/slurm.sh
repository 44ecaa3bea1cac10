#!/bin/bash
# Multi-node training under SLURM: one task per node, accelerate starts 8 processes on each.
#   sbatch --nodes=4 mvdepth/configs/accelerate/slurm.sh experiment=paper_depth pe=dppe_dual
#SBATCH --job-name=mvdepth
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --time=72:00:00
set -euo pipefail
MAIN_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
srun bash -c "accelerate launch \
  --config_file mvdepth/configs/accelerate/8gpu.yaml \
  --num_machines $SLURM_NNODES --num_processes $((SLURM_NNODES * 8)) \
  --machine_rank \$SLURM_NODEID --main_process_ip $MAIN_ADDR --main_process_port 29500 \
  -m mvdepth.train.cli $*"
