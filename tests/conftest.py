"""Test configuration: float64 and loud broadcasting, as in diffrax's test suite."""

import jax

import qcar_jax  # noqa: F401  (turns on float64)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
