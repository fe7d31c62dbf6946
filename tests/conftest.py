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
# QCAR_JAX_TEST_FAST_CODEGEN=1 (.ci/run's first pass) also turns off LLVM's optimisation
# (--xla_backend_optimization_level=0; XLA's default is 3, and levels 1-3 give bit-identical
# results here). Measured 2026-12-18 on tests/test_rollout_costs.py: 137 -> 83 s of CPU. It changes
# rounding (no fused multiply-adds: a 3-s rollout of the chapter's loop moves by 8e-16 relative),
# which the chapter's ill-conditioned loop (gains to 2e22) amplifies past three tests' tolerances
# (DEFAULT_CODEGEN below); those run in .ci/run's second pass, with LLVM's optimisation on.
NO_LLVM_OPT_FLAG = "--xla_backend_optimization_level=0"
FAST_CODEGEN = os.environ.get("QCAR_JAX_TEST_FAST_CODEGEN") == "1"


def _flag_works(flags: str) -> bool:
    """Whether this jaxlib starts with ``flags`` (one that does not know a flag aborts)."""
    probe = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    try:
        env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
        return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=300).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def _use_fast_compile_flag() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("QCAR_JAX_TEST_XLA_DEFAULTS") == "1":
        return
    wanted = [FAST_COMPILE_FLAG] + ([NO_LLVM_OPT_FLAG] if FAST_CODEGEN else [])
    missing = [f for f in wanted if f.split("=")[0] not in flags]
    if not missing:  # (set already: a worker or subprocess inheriting the first process's flags)
        return
    with_flags = " ".join([flags, *missing]).strip()
    if _flag_works(with_flags):
        os.environ["XLA_FLAGS"] = with_flags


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


# ---------------------------------------------------------------------------------------- tiers
# CI (.ci/run) runs every test function, but of the costliest parametrised ones only the variants
# named here; their other variants carry the `full` marker and run by hand
# (`python -m pytest -m full tests`, or everything: `python -m pytest -m "" tests`). A name here
# that no longer matches a collected variant is an error, so a renamed case never drops out of CI
# unnoticed. Chosen so that every controller family, scheme, Extended option and discretisation
# still meets an independent check in CI (docs/testing.md, "Tiers").
CI_VARIANTS = {
    "test_extended_reference.py::test_extended_matches_reference": [
        "a_model_paper",
        "a_lumped_m3_sine",
        "b_lowpass_model_sine",
        "c_reference_lumped_sine",
        "d_heavy_reference_model_paper",
    ],
    "test_extended_reference.py::test_reference_chapter_case_matches_reference_py": ["model-poles0"],
    "test_docs.py::test_python_examples_run": [
        "README.md",
        "docs/getting-started.md",
        "docs/model.md",
        "docs/roads.md",
        "docs/costs.md",
        "docs/beyond.md",
    ],
    # gradients against finite differences for these families; the cost-only path against the
    # Trajectory path for the others (and the generic assembly for all of them, every variant).
    # The model scheme has both elsewhere: test_grad.py (Richardson central differences) and
    # test_rollout_costs.py::test_gradient_equals_trajectory_path_and_finite_differences.
    "test_controllers.py::test_gradient_matches_finite_differences": [
        "extended_lowpass",
        "lqg",
        "fixed_order",
    ],
    "test_rollout_costs.py::test_every_family_equals_the_trajectory_path": [
        "lumped",
        "passive",
        "extended_model",
        "extended_lumped",
        "skyhook",
        "skyhook_semi",
        "skyhook_estimated",
        "lqr",
    ],
    "test_controllers.py::test_digital_converges_to_the_continuous_loop_at_first_order": ["fixed_order"],
    "test_digital.py::test_spectral_radius_matches_independent_monodromy": ["True-zoh", "False-tustin"],
    "test_reference.py::test_own_case_random_road_mismatched_plant_matches_reference": ["model"],
    "test_reference.py::test_default_smooth_road_matches_reference": ["model"],
    "test_tune_structures.py::test_tuning_gradient_matches_finite_differences": ["lqr"],
    "test_grad.py::test_gradient_matches_richardson_central_differences": ["model"],
    "test_interop.py::test_poles_are_closed_loop_eigenvalues": [
        "params0-lqr",
        "params2-skyhook",
        "params3-model",
        "params6-lumped",
    ],
    "test_interop.py::test_digital_is_the_sampled_loop": ["params1-lumped-digital1", "params2-lqr-digital2"],
    "test_rollout_costs.py::test_unrolled_scan_gives_the_same_rollout_and_costs": ["digital"],
    "test_rollout_costs.py::test_checkpoint_is_a_static_argument_that_changes_the_program": ["rollout_costs"],
    "test_rollout_costs.py::test_digital_loop_equals_the_trajectory_path": ["tustin-delay-noise"],
    "test_rollout_costs.py::test_chapter_schemes_by_name_with_substeps_and_t_start": ["lumped"],
    "test_simulate.py::test_convergence_order_is_four": ["model"],
    "test_state_space.py::test_the_sampled_lqg_is_stable_at_1khz_where_the_continuous_design_is_not": ["True"],
    "test_bench_solvers.py::test_matched_tolerance_really_reaches_the_target": [
        "scipy Radau",
        "scipy LSODA",
        "python-control Radau (exact road)",
    ],
    "test_stability_smooth.py::test_loop_measure_matches_scipy_and_bounds_the_abscissa": ["model-1e-06"],
}

# Whole tests that run by hand (`full`), with the benchmarks they check: the benchmark harnesses'
# long cases (qcar_jax.bench: the solver comparison against its tight reference, the quick
# gradient-vs-DFO comparison, the step profile). Their argument checks and the cheap cases stay
# in CI. A file name alone means every test of the file.
FULL_ONLY = {
    "test_bench_dfo.py",
    "test_bench_solvers.py::test_tight_reference_agrees_with_independent_reference",
    "test_bench_solvers.py::test_solver_comparison_rows_and_table",
    "test_bench_solvers.py::test_sampled_road_input_plateaus_and_is_not_met",
    "test_bench_harness.py::test_rebuilt_step_matches_simulate",
    "test_bench_harness.py::test_profile_limits_compile_tiny",
}

# Tests (all variants: None) whose tolerance the rounding of unoptimised code exceeds (measured under
# QCAR_JAX_TEST_FAST_CODEGEN=1: Extended.from_poles against the chapter's loop 7e-6 where 1e-8 is
# asked; the smooth stability measure at eps 1e-6 against SciPy): deselected, and named, in a
# fast-codegen run; .ci/run runs them in its second pass.
DEFAULT_CODEGEN = {
    "test_extended.py::test_from_poles_reproduces_the_chapter": None,
    "test_stability_smooth.py::test_loop_measure_matches_scipy_and_bounds_the_abscissa": ["model-1e-06"],
}


def _key(item) -> str:
    return f"{item.path.name}::{getattr(item, 'originalname', item.name)}"


def _variant(item) -> str | None:
    cs = getattr(item, "callspec", None)
    return cs.id if cs is not None else None


def pytest_collection_modifyitems(config, items):
    seen: dict[str, set] = {}
    for item in items:
        k, v = _key(item), _variant(item)
        if k in CI_VARIANTS or k in DEFAULT_CODEGEN:
            seen.setdefault(k, set()).add(v)
        if k in FULL_ONLY or item.path.name in FULL_ONLY:
            seen.setdefault(k if k in FULL_ONLY else item.path.name, set()).add(v)
            item.add_marker(pytest.mark.full)
        if k in CI_VARIANTS:
            if v not in CI_VARIANTS[k]:
                item.add_marker(pytest.mark.full)
        if k in DEFAULT_CODEGEN and (DEFAULT_CODEGEN[k] is None or v in DEFAULT_CODEGEN[k]):
            item.add_marker(pytest.mark.default_codegen)
    for k, keep in CI_VARIANTS.items():
        if not keep:
            raise pytest.UsageError(f"tests/conftest.py: CI_VARIANTS[{k!r}] names no variant (CI would skip it)")
    # (a run of chosen node ids collects only those variants: nothing to compare with there)
    by_node_id = any("::" in str(a) for a in getattr(config, "args", ()))
    files = {_key(i).split("::")[0] for i in items}
    stale_whole = [] if by_node_id else [k for k in FULL_ONLY if k.split("::")[0] in files and k not in seen]
    if stale_whole:
        raise pytest.UsageError(
            f"tests/conftest.py: FULL_ONLY names {sorted(stale_whole)[0]!r}, which is not collected"
        )
    for table in () if by_node_id else (CI_VARIANTS, DEFAULT_CODEGEN):
        for k, keep in table.items():
            stale = set(keep or ()) - seen.get(k, set()) if k in seen else set()
            if stale:
                raise pytest.UsageError(f"tests/conftest.py: {k} has no variant {sorted(stale)[0]!r}")
    if FAST_CODEGEN:
        out = [i for i in items if i.get_closest_marker("default_codegen")]
        if out:
            items[:] = [i for i in items if not i.get_closest_marker("default_codegen")]
            config.hook.pytest_deselected(items=out)
            rep = config.pluginmanager.get_plugin("terminalreporter")
            if rep is not None:
                rep.write_line(
                    f"QCAR_JAX_TEST_FAST_CODEGEN=1: {len(out)} default_codegen tests deselected "
                    "(run them without it: .ci/run's second pass)"
                )


@pytest.fixture(scope="session")
def experiment():
    """``experiment(name)``: the study script experiments/<name>.py loaded as a module (once per
    session; the scripts are not a package: each puts experiments/ on sys.path for its siblings)."""
    import importlib.util
    from pathlib import Path

    loaded: dict = {}

    def load(name: str):
        if name not in loaded:
            path = Path(__file__).resolve().parents[1] / "experiments" / f"{name}.py"
            spec = importlib.util.spec_from_file_location(f"experiment_{name}", path)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            loaded[name] = mod
        return loaded[name]

    return load
