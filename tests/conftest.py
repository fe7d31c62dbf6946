"""Test configuration: float64 and loud broadcasting, as in diffrax's test suite."""

import os

import jax

import qcar_jax  # noqa: F401  (turns on float64)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Many tests compile the same small rollouts (same shapes, new closures): a persistent
# compilation cache (keyed by the HLO, the JAX version and the flags) lets later
# compilations reuse earlier ones within a run. One cache per checkout (under pytest's own
# ignored .pytest_cache): a cache shared by test runs of several checkouts at once was seen
# to hand one of them an entry that segfaulted on load.
_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_cache = os.environ.get("QCAR_JAX_TEST_CACHE", os.path.join(_root, ".pytest_cache", "qcar_jax_jit_cache"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
