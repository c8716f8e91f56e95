"""Session configuration for the test suite.

The tests compare float64 renderings with 1e-12 tolerances, so float64 is
enabled here, at import of this conftest, before any test module builds an
array. Library code never does this (see the style guide:
the dtype follows the inputs); float32 tests pass float32 inputs explicitly.
"""

import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# Most of the suite's time is XLA compilation, and many tests compile the same
# programs (the same renderer on the same shapes, in both pytest-xdist
# workers). JAX's persistent compilation cache lets a later compile of an
# identical program load the earlier result; it is keyed by the program, the
# compile options and the jax/jaxlib versions, so reuse cannot change a result.
# A fresh checkout starts with an empty cache (what CI measures).
# One cache per pytest-xdist worker: two processes writing and reading one
# cache directory crashed a worker twice in one run (segfaults inside
# jax's compilation_cache get_executable_and_time / put_executable_and_time).
JAX_CACHE = Path(os.environ.get("SHADOWFIT_TEST_JAX_CACHE", Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax"))
JAX_CACHE = JAX_CACHE / os.environ.get("PYTEST_XDIST_WORKER", "main")
jax.config.update("jax_compilation_cache_dir", str(JAX_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
os.environ.setdefault("SHADOWFIT_JAX_CACHE", str(JAX_CACHE))  # a shadowfit subprocess uses it too, not ~/.cache


@pytest.fixture(autouse=True, scope="session")
def _x64_enabled():
    """Fail loudly if anything switched float64 off during the session."""
    assert jax.config.jax_enable_x64, "jax_enable_x64 was turned off during the test session"
    yield
    assert jax.config.jax_enable_x64, "jax_enable_x64 was turned off during the test session"


# The suite runs in two processes, whole files each (pytest-xdist --dist loadfile), handed out in
# collection order. A long file collected last runs alone at the end, so the longest files (most of
# their time is XLA compilation; measured on fresh clones) are collected first.
LONGEST_FIRST = (
    "tests/render/test_shadows.py",
    "tests/batch/test_batch.py",
    "tests/cli/test_demo.py",
    "tests/fit/test_fit_capture.py",
    "tests/fit/test_robustness.py",
    "tests/render/test_gradients.py",
    "tests/render/test_hard_cases.py",
    "tests/fit/test_realistic_recovery.py",
)


def pytest_collection_modifyitems(config, items):
    root = Path(__file__).resolve().parent.parent

    def rank(item):
        path = Path(str(item.fspath)).resolve().relative_to(root).as_posix()
        return LONGEST_FIRST.index(path) if path in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order within a file, and of the other files, is kept
