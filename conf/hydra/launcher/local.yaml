# submitit's local executor (subprocesses on this machine): the same code path as SLURM,
# for trying a launcher set-up before a cluster run: hydra/launcher=local
defaults:
  - submitit_local

timeout_min: 60
cpus_per_task: 1
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 4
nodes: 1
