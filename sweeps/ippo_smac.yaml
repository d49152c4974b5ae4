# IPPO on SMAC maps over seeds: wandb sweep sweeps/ippo_smac.yaml
program: algos/ippo_smac.py
method: grid
metric:
  name: charts/win_rate
  goal: maximize
parameters:
  map-name:
    values: [2s3z, 8m, 3s5z]
  seed:
    values: [1, 2, 3]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
