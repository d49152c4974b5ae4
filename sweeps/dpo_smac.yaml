# DPO on SMAC maps (SMAX where StarCraft II is absent) with a d_target grid: wandb sweep sweeps/dpo_smac.yaml
program: algos/dpo_smac.py
method: grid
metric:
  name: charts/win_rate
  goal: maximize
parameters:
  map-name:
    values: [2s3z, 8m, 3s5z]
  d-target:
    values: [0.002, 0.02, 0.2]
  seed:
    values: [1, 2, 3]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
