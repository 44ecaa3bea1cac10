# accelerate launch --config_file mvdepth/configs/accelerate/1gpu.yaml -m mvdepth.train.cli experiment=...
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
gpu_ids: '0'
mixed_precision: bf16
machine_rank: 0
main_training_function: main
use_cpu: false
