# IPPO on the paper's MuJoCo partitions over seeds: wandb sweep sweeps/ippo_mamujoco.yaml
program: algos/ippo_mamujoco.py
method: grid
metric:
  name: charts/episodic_return
  goal: maximize
parameters:
  env-id:
    values: [HalfCheetah, Hopper]
  seed:
    values: [1, 2, 3]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
