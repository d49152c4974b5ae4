"""PettingZoo-compatible environment ports used by the cleandpo scripts (importable as ``cleandpo.envs``).

Each module follows PettingZoo's pattern: ``parallel_env(...)`` gives one copy as a ParallelEnv; natively batched
families also offer ``batched_env(num_envs, ...)``, which `cleandpo.vector.VectorEnv` steps as one array operation.
"""
