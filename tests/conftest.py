"""Test configuration: float64 and loud broadcasting, as in diffrax's test suite; compiled
programs released before the process runs out of memory mappings."""

import gc
import os
import subprocess
import sys

# XLA:CPU's fusion emitters (the MLIR kernel generators, its default) compile this project's
# programs about twice as slowly as the classic LLVM emitters (measured 2026-12-17, jax 0.10.2:
# a 3-s tuning gradient 6.0 -> 3.1 s of XLA compile; tests/test_rollout_costs.py +
# test_stability.py 281 -> 156 s), and a test spends about half its time compiling. The suite
# runs with the classic emitters (results equal to rounding; the package itself keeps XLA's
# default, which runs a batched rollout ~1.3x faster). Set before jax is imported (XLA reads
# XLA_FLAGS when its backend starts) and inherited by the xdist workers and every subprocess
# the tests start. A jaxlib that does not know the flag would abort on it, so it is probed in
# a child process first. QCAR_JAX_TEST_XLA_DEFAULTS=1 keeps XLA's defaults. Not used:
# --xla_backend_optimization_level=0 (measured on a fresh clone: .ci/run 25.6 -> 16.5 min, but
# it changed ill-conditioned results by up to 1e-6 relative: Extended.from_poles against the
# chapter's loop 7e-6 where the test asks 1e-8, the smooth stability measure against SciPy, a
# FixedOrder tuning gradient against finite differences; 4 failures).
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _use_fast_compile_flag() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("QCAR_JAX_TEST_XLA_DEFAULTS") == "1" or "xla_cpu_use_fusion_emitters" in flags:
        return
    with_flag = (flags + " " + FAST_COMPILE_FLAG).strip()
    probe = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    try:
        env = dict(os.environ, XLA_FLAGS=with_flag, JAX_PLATFORMS="cpu")
        ok = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=300).returncode == 0
    except (OSError, subprocess.SubprocessError):
        ok = False
    if ok:
        os.environ["XLA_FLAGS"] = with_flag


_use_fast_compile_flag()

import jax  # noqa: E402
import pytest  # noqa: E402

import qcar_jax  # noqa: F401, E402  (turns on float64)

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


# Every live XLA:CPU executable keeps its JIT-compiled code in its own memory mappings
# (~10-30 each), and jit caches keep every program a test compiled alive. A process may hold
# at most vm.max_map_count mappings (65530 by default); at the limit LLVM's mmap fails
# ("LLVM compilation error: Cannot allocate memory") and the process dies (segfault/abort
# inside XLA). The programs the whole suite compiles need more than that (measured: the
# per-module peaks add up past 65530; tests/test_digital.py alone reaches ~16k), so the
# caches are dropped after every module and, within a module, whenever the count passes a
# third of the limit.
# tests/xla_map_limit_repro.py reproduces the crash; tests/test_memory_maps.py checks
# that releasing the caches gives the mappings back.
def _max_map_count() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


MAX_MAPS = _max_map_count()
CLEAR_AT = MAX_MAPS // 3


def n_maps() -> int:
    """This process's memory mappings (0 where /proc is absent)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return 0


def release_compiled_programs() -> None:
    """Drop every jit cache, then collect the cycles that may still hold executables."""
    jax.clear_caches()
    gc.collect()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item, nextitem):
    """After a test's fixtures are torn down: release compiled programs at the end of each
    module, or sooner when the mappings pass a third of the limit."""
    result = yield
    module = getattr(item, "module", None)
    if nextitem is None or getattr(nextitem, "module", None) is not module or n_maps() > CLEAR_AT:
        release_compiled_programs()
    return result
