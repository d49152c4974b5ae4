# DPO on the paper's MuJoCo partitions with its d_target grid: wandb sweep sweeps/dpo_mamujoco.yaml
program: algos/dpo_mamujoco.py
method: grid
metric:
  name: charts/episodic_return
  goal: maximize
parameters:
  env-id:
    values: [HalfCheetah, Hopper]
  d-target:
    values: [0.0001, 0.001, 0.01]
  seed:
    values: [1, 2, 3]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
