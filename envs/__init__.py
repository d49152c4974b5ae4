"""PettingZoo environments of the cleandpo scripts (``cleandpo.envs``): ``parallel_env(...)`` gives one copy as a
ParallelEnv, ``batched_env(num_envs, ...)`` the copies `cleandpo.vector.VectorEnv` steps."""
