# One node, 8 GPUs, DDP:
#   accelerate launch --config_file mvdepth/configs/accelerate/8gpu.yaml -m mvdepth.train.cli \
#       experiment=paper_depth pe=dppe_dual
# Several nodes: the same file with num_machines, machine_rank, main_process_ip/port set per node
# (mvdepth/configs/accelerate/slurm.sh does this under SLURM), or pass them on the command line.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
gpu_ids: all
mixed_precision: bf16
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
