"""Session-wide test settings.

SMAX (JAX) dominates the suite's cost through JIT compilation, which every test process would otherwise redo for the
same functions: one persistent compilation cache in a temporary folder is shared by this test session and by every
script it starts (they inherit the environment), and every compile is cached however short it was. The variables are
set before anything imports JAX, which reads them once.
"""

from __future__ import annotations

import os
import shutil
import tempfile

_JAX_CACHE = tempfile.mkdtemp(prefix="cleandpo-test-jax-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"


def pytest_sessionfinish(session, exitstatus) -> None:
    shutil.rmtree(_JAX_CACHE, ignore_errors=True)
