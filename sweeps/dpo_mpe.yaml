# DPO on the three MPE tasks, the paper's d_target grid: wandb sweep sweeps/dpo_mpe.yaml
program: algos/dpo_mpe.py
method: grid
metric:
  name: charts/episodic_return
  goal: maximize
parameters:
  env-id:
    values: [simple_spread, line_control, circle_control]
  d-target:
    values: [0.001, 0.01, 0.1]
  seed:
    values: [1, 2, 3]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
