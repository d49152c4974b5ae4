# Independent Q-learning on the stochastic game over seeds: wandb sweep sweeps/iql_stochastic_game.yaml
program: algos/iql_stochastic_game.py
method: grid
metric:
  name: charts/normalized_score
  goal: maximize
parameters:
  learning-rate:
    values: [0.0005, 0.0001]
  seed:
    values: [1, 2, 3, 4, 5]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
