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
"""

from __future__ import annotations

import jax
import pytest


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
