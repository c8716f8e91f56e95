"""Session configuration for the test suite.

The tests compare float64 renderings with 1e-12 tolerances, so float64 is
enabled here, at import of this conftest, before any test module builds an
array. Library code never does this (see the style guide:
the dtype follows the inputs); float32 tests pass float32 inputs explicitly.
"""

import gc
import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# JAX's persistent compilation cache is off in the suite unless SHADOWFIT_TEST_JAX_CACHE names a
# directory (one cache per pytest-xdist worker inside it): CI runs cold anyway. The worker crashes
# once blamed on the cache (segfaults while loading a cached executable) were the memory-mapping
# limit below: they happened with the cache off too. A shadowfit command run by a test gets no
# cache either (SHADOWFIT_JAX_CACHE=off), unless the test sets one itself.
_TEST_CACHE = os.environ.get("SHADOWFIT_TEST_JAX_CACHE", "").strip()
if _TEST_CACHE:
    JAX_CACHE = Path(_TEST_CACHE).expanduser() / os.environ.get("PYTEST_XDIST_WORKER", "main")
    jax.config.update("jax_compilation_cache_dir", str(JAX_CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    os.environ.setdefault("SHADOWFIT_JAX_CACHE", str(JAX_CACHE))
else:
    os.environ.setdefault("SHADOWFIT_JAX_CACHE", "off")

@pytest.fixture(autouse=True, scope="session")
def _x64_enabled():
    """Fail loudly if anything switched float64 off during the session."""
    assert jax.config.jax_enable_x64, "jax_enable_x64 was turned off during the test session"
    yield
    assert jax.config.jax_enable_x64, "jax_enable_x64 was turned off during the test session"



# Every compiled XLA CPU executable holds a few memory mappings (its code and data sections) for as
# long as JAX's caches keep it, and a pytest-xdist worker compiles thousands of programs. Near the
# kernel's limit on mappings per process (vm.max_map_count, 65530 by default) an mmap inside XLA's
# compiler fails and the worker dies with a segfault (seen in compilation and in loading a cached
# executable, late in cold runs, in both workers; the file passes when rerun alone). After each
# test, a worker whose mapping count passed a quarter of the limit drops JAX's caches: the tests
# after it recompile what they need, and nothing else changes.
def _mapping_limit() -> int:
    try:
        return int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return 65530


MAPPING_BUDGET = _mapping_limit() // 4


def _mapping_count() -> int | None:
    try:
        with open("/proc/self/maps", "rb") as maps:
            return sum(1 for _ in maps)
    except OSError:  # not Linux: nothing to watch
        return None


@pytest.fixture(autouse=True)
def _bounded_memory_mappings():
    yield
    count = _mapping_count()
    if count is not None and count > MAPPING_BUDGET:
        jax.clear_caches()
        gc.collect()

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
