"""Float64 policy.

The observer's states span twenty orders of magnitude (L ~ 20, xi'''' ~ 1e20)
and its gains reach 2e22, so float32 is useless here. Importing ``qcar_jax``
switches JAX to 64-bit mode (``jax_enable_x64``); every public entry point
calls :func:`require_x64`, which raises if someone switched it off again
afterwards, instead of silently computing in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def enable_x64() -> None:
    """Turn on JAX's 64-bit mode (idempotent)."""
    jax.config.update("jax_enable_x64", True)


def require_x64() -> None:
    """Raise ``RuntimeError`` unless JAX computes in float64 by default."""
    if jnp.zeros(()).dtype != jnp.float64:
        raise RuntimeError(
            "qcar_jax needs float64 but JAX is in 32-bit mode: do not set "
            "jax_enable_x64=False (or JAX_ENABLE_X64=0) after importing qcar_jax; "
            "call jax.config.update('jax_enable_x64', True)."
        )
