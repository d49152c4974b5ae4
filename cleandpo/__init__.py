"""cleandpo: the shared library behind the single-file DPO / IPPO scripts in ``algos/``.

The algorithms live in the scripts; this package holds what several scripts use: the vector runner
(`cleandpo.vector`), the environment ports (`cleandpo.envs`) and small shared utilities.
"""

from pathlib import Path as _Path

# In a source checkout envs/ sits beside this folder (an installed wheel places it at cleandpo/envs); let
# ``import cleandpo.envs`` find it there too, so `python -m pytest` from the repository root works uninstalled.
_checkout_envs = _Path(__file__).resolve().parent.parent / "envs"
if not (_Path(__file__).resolve().parent / "envs").is_dir() and (_checkout_envs / "__init__.py").is_file():
    __path__.append(str(_checkout_envs.parent))  # noqa: F821 (the package __path__)

__version__ = "0.1.0"
