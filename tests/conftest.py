import gc
import os
import tempfile

# Tracing makes many short-lived objects, and Python's cyclic collector, run every 700
# allocations, took 14 % of the suite's tracing time (benchmarks/suite_compile.py: 3.49 -> 3.05 s
# tracing a rollout and two gradients): the objects of the imports are set aside, and the
# collector runs less often.
gc.freeze()
gc.set_threshold(50000, 20, 100)

# The tests compile XLA:CPU programs with the loop emitters instead of the newer fusion
# emitters, LLVM at -O0 instead of -O3, and no alias or invariant-load metadata in the LLVM IR
# (set before JAX starts; subprocesses inherit it). Most of the suite's time is XLA compilation:
# the emitters take 40-50 % off each compile (full-model rollout 1.3 -> 0.9 s, its gradient
# 3.8 -> 2.3 s, the board 2.3 -> 1.2 s; jax 0.10.2); -O0 on top takes the cold suite on 2 cores
# from 228 s (the emitters alone) to 177 s, for slower code in the few run-bound tests; the
# metadata, which LLVM at -O0 hardly reads, costs another 10 % of each compile
# (benchmarks/suite_compile.py: 4.64 -> 4.16 s for a rollout and two gradients). -O3 contracts
# multiply-adds into FMAs, -O0 does not, so the two round differently: what users run (the
# defaults) computes the same to round-off, which
# tests/test_properties.py::test_the_tests_compiler_computes_what_users_get checks by
# compiling programs both ways. CFC_JAX_TEST_DEFAULT_XLA=1 runs the suite with the defaults.
# An XLA_FLAGS that names the emitters already is left as it is (the user's choice).
TEST_XLA_FLAG = ("--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
                 " --xla_llvm_enable_alias_scope_metadata=false --xla_llvm_enable_noalias_metadata=false"
                 " --xla_llvm_enable_invariant_load_metadata=false")
if os.environ.get("CFC_JAX_TEST_DEFAULT_XLA") != "1" and "xla_cpu_use_fusion_emitters" not in os.environ.get(
        "XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAG).strip()

# Loop kernels, as the CLI and use_host_devices ask for them (cfc_jax.use_loop_kernels): the
# suite runs what users run, and its subprocesses (which inherit XLA_FLAGS) compile the same
# way, so a sweep store written by one is resumed by another. CFC_JAX_LOOP_KERNELS=0 runs the
# suite, subprocesses included, without them.
from cfc_jax._compile import use_loop_kernels  # noqa: E402

use_loop_kernels()

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

# float64 and strict dtype promotion for the tests only; the library never sets them.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

# One persistent compilation cache for this process and every subprocess a test starts
# (they inherit the environment): a program compiled once, in any of them, is loaded by
# the others and by the next run of the suite.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "cfc_jax_test_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
os.environ.setdefault("CFC_JAX_CACHE_DIR", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

# Property tests draw the same examples on every run (CI must not pass or fail by the luck of
# the draw); HYPOTHESIS_PROFILE=explore draws new ones on each run, to look for failures.
settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def paper():
    import cfc_jax

    return cfc_jax.paper_params()


@pytest.fixture
def fresh_compiler_options(monkeypatch):
    """cfc_jax.compiler_options computed afresh: XLA's acceptance check of each option (cached
    per process) cleared before and after, the user's opt-out unset."""
    from cfc_jax import _compile

    monkeypatch.delenv(_compile.OPT_OUT, raising=False)
    _compile.accepted.cache_clear()
    yield
    _compile.accepted.cache_clear()


def pytest_collection_modifyitems(config, items):
    # The longest tests (marked slow) first: with -n 2 the short ones then fill both workers
    # to the end instead of one worker finishing a long test alone (stable: the same order
    # on every worker, as xdist requires).
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
