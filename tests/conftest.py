"""Test configuration: float64 and loud broadcasting, as in diffrax's test suite."""

import os
import tempfile

import jax

import qcar_jax  # noqa: F401  (turns on float64)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Many tests compile the same small rollouts (same shapes, new closures): a persistent
# compilation cache (keyed by the HLO, the JAX version and the flags) lets later
# compilations reuse earlier ones within a run.
_cache = os.environ.get("QCAR_JAX_TEST_CACHE", os.path.join(tempfile.gettempdir(), "qcar_jax_test_jit_cache"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
