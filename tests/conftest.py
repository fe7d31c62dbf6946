"""Test configuration: float64 and loud broadcasting, as in diffrax's test suite."""

import os

import jax
import pytest

import qcar_jax  # noqa: F401  (turns on float64)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# A persistent compilation cache (keyed by the HLO, the JAX version and the flags) would let
# tests reuse each other's compilations, but loading an executable that this same process
# had written crashed the interpreter (segfault / abort inside jax's compilation_cache, in
# tests/test_tune.py, twice on clean clones), so it is opt-in: QCAR_JAX_TEST_CACHE=DIR.
_cache = os.environ.get("QCAR_JAX_TEST_CACHE")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop the jit caches after each test module (compiled programs pile up otherwise)."""
    yield
    jax.clear_caches()
