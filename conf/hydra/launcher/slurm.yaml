# One SLURM job per sweep point: python -m torchmosaic.train -m hydra/launcher=slurm ...
# Needs hydra-submitit-launcher; set partition/account for your cluster.
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 4
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 8
nodes: 1
partition: null
account: null
array_parallelism: 64
setup: []
