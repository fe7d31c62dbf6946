"""The suite's guard against XLA's memory-map exhaustion (tests/conftest.py): every live
compiled program holds memory mappings, and releasing the jit caches gives them back.
(tests/xla_map_limit_repro.py shows the crash at vm.max_map_count.)"""

import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import n_maps, release_compiled_programs  # noqa: E402

pytestmark = pytest.mark.skipif(n_maps() == 0, reason="needs /proc/self/maps (Linux)")


@partial(jax.jit, static_argnums=1)
def _program(x, i):
    return jnp.sin(x * i) + jnp.cumsum(x) ** 2


def test_released_programs_give_their_mappings_back():
    n = 25
    release_compiled_programs()
    client = jax.devices()[0].client
    x = jnp.ones(16)
    x.block_until_ready()
    maps0, exe0 = n_maps(), len(client.live_executables())
    for i in range(1, n + 1):
        _program(x, i).block_until_ready()
    maps1, exe1 = n_maps(), len(client.live_executables())
    assert exe1 >= exe0 + n, (exe0, exe1)  # the jit cache keeps every program alive ...
    assert maps1 >= maps0 + 2 * n, (maps0, maps1)  # ... each with mappings of its own
    release_compiled_programs()
    maps2, exe2 = n_maps(), len(client.live_executables())
    assert exe2 <= exe0, (exe0, exe2)
    assert maps2 - maps0 <= 0.2 * (maps1 - maps0), (maps0, maps1, maps2)
