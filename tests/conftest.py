"""Shared fixtures: a PRNG key and float64 contexts for gradient and oracle tests.

``x64`` enables float64 for one test; ``x64_module`` for a whole module (use
it with ``pytestmark = pytest.mark.usefixtures("x64_module")``, which
hypothesis accepts, unlike a function-scoped fixture). Arrays built at import
time are float32: build float64 inputs inside the test.

After every test module, JAX's compilation caches are cleared
(:func:`_clear_jax_caches`): each XLA:CPU executable a cache keeps alive
holds about three memory mappings (code, read-only data, data), and without
this one process running the whole suite reaches Linux's ``vm.max_map_count``
(65530), where XLA:CPU's compiler fails to allocate and segfaults or aborts.

One test run shares one persistent compilation cache (JAX's, in a fresh
temporary directory removed when the run ends, so no run sees another's):
a kernel compiled again after that clearing, by the other pytest-xdist
worker, or by a benchmark's or a fault test's child process (they inherit
``JAX_COMPILATION_CACHE_DIR``) is read back instead of compiled. Every
compilation is stored, however small or quick (JAX stores only those over a
second by default), so the toy kernels that several files, the other worker
and the children compile again are read back too. The two thresholds are
set as environment variables, so the children inherit them. A
``JAX_COMPILATION_CACHE_DIR`` already set is used as it is and never removed.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import jax
import pytest

_CACHE_VARIABLE = "JAX_COMPILATION_CACHE_DIR"
_THRESHOLDS = {
    "jax_persistent_cache_min_compile_time_secs": 0.0,
    "jax_persistent_cache_min_entry_size_bytes": -1,
}
# Set in the first process that loads this file (pytest-xdist's controller, or
# a plain pytest run); its workers and children inherit the variable.
_OWN_CACHE = _CACHE_VARIABLE not in os.environ
if _OWN_CACHE:
    os.environ[_CACHE_VARIABLE] = tempfile.mkdtemp(prefix="kdiff-test-jax-cache-")
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VARIABLE])
for _name, _value in _THRESHOLDS.items():
    os.environ.setdefault(_name.upper(), str(_value))
    jax.config.update(_name, type(_value)(os.environ[_name.upper()]))


def pytest_unconfigure(config):
    """The process that made this run's compilation cache removes it."""
    if _OWN_CACHE:
        shutil.rmtree(os.environ[_CACHE_VARIABLE], ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def _clear_jax_caches():
    """Drop every compiled executable once a module's tests are done."""
    yield
    jax.clear_caches()


@pytest.fixture
def key() -> jax.Array:
    return jax.random.key(0)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def x64_module():
    with jax.enable_x64(True):
        yield


def pytest_collection_modifyitems(config, items):
    """Run the files holding ``slow`` tests first, most such tests first.

    With ``--dist loadfile`` a worker takes the next file when it finishes
    one; pytest-xdist's default order (most tests first) would leave the few
    long end-to-end files to the end, where one worker runs them while the
    other idles (run it with ``--no-loadscope-reorder``, as the Makefile
    does). The order within a file is kept.
    """
    slow: dict[str, int] = {}  # file -> its slow tests, in collection order
    for item in items:
        path = item.nodeid.split("::")[0]
        slow[path] = slow.get(path, 0) + (item.get_closest_marker("slow") is not None)
    rank = {path: (-count, i) for i, (path, count) in enumerate(slow.items())}
    items.sort(key=lambda item: rank[item.nodeid.split("::")[0]])
