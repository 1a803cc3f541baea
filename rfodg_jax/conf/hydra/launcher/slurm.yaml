# SLURM through submitit: one dataset job per GPU node slot. Use as
#   python scripts/generate.py -m hydra/launcher=slurm hydra.launcher.partition=gpu seed=0,1,2,3
# and adjust the resources to your cluster (any submitit_slurm key works here).
defaults:
  - submitit_slurm

timeout_min: 240
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 16          # the host encodes PNGs and Parquet: give the job the node's cores
mem_gb: 64
partition: null
array_parallelism: 64
setup:
  - export NCCL_NVLS_ENABLE=0   # keep NVLink multicast off on shared nodes
