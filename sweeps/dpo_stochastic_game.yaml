# The paper's d_target ablation on the stochastic game: wandb sweep sweeps/dpo_stochastic_game.yaml, then
# wandb agent ENTITY/PROJECT/SWEEP_ID on as many machines as you like (run from the repository root).
program: algos/dpo_stochastic_game.py
method: grid
metric:
  name: charts/normalized_score
  goal: maximize
parameters:
  d-target:
    values: [0.001, 0.01, 0.1, 1.0]
  seed:
    values: [1, 2, 3, 4, 5]
command:
  - ${env}
  - python
  - ${program}
  - --track
  - ${args}
