# IPPO on the three MPE tasks over seeds: wandb sweep sweeps/ippo_mpe.yaml
program: algos/ippo_mpe.py
method: grid
metric:
  name: charts/episodic_return
  goal: maximize
parameters:
  env-id:
    values: [simple_spread, line_control, circle_control]
  seed:
    values: [1, 2, 3]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
