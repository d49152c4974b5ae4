# IPPO on the stochastic game over seeds (and the clipping range): wandb sweep sweeps/ippo_stochastic_game.yaml
program: algos/ippo_stochastic_game.py
method: grid
metric:
  name: charts/normalized_score
  goal: maximize
parameters:
  clip-coef:
    values: [0.1, 0.2, 0.3]
  seed:
    values: [1, 2, 3, 4, 5]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
