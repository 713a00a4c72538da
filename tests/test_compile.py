"""cfc_jax.compiler_options: which XLA options cfc_jax compiles its programs with, and that
they change only how XLA generates code, not what it computes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax
from cfc_jax import _compile


@pytest.fixture
def fresh(monkeypatch):
    # the CPU's flags and the acceptance check are cached per process: test them afresh
    _compile.accepted.cache_clear()
    yield monkeypatch
    _compile.accepted.cache_clear()


def test_512_bit_vectors_exactly_where_the_cpu_has_avx512(fresh):
    fresh.setattr(_compile, "cpu_flags", lambda: frozenset({"fpu", "avx2", "avx512f", "avx512dq"}))
    assert cfc_jax.compiler_options() == {"xla_cpu_prefer_vector_width": 512}
    assert cfc_jax.compiler_options("full", jnp.float64) == {"xla_cpu_prefer_vector_width": 512}
    assert cfc_jax.compiler_options("reduced", jnp.float64) == {"xla_cpu_prefer_vector_width": 512,
                                                                "xla_cpu_use_fusion_emitters": False}
    assert cfc_jax.compiler_options("reduced", jnp.float32) == {"xla_cpu_prefer_vector_width": 512}
    fresh.setattr(_compile, "cpu_flags", lambda: frozenset({"fpu", "avx2", "fma"}))
    assert cfc_jax.compiler_options() == {}
    assert cfc_jax.compiler_options("reduced", "float64") == {"xla_cpu_use_fusion_emitters": False}
    options = cfc_jax.compiler_options()
    options["x"] = 1  # a new dict each call: a caller's change does not leak into the next
    assert cfc_jax.compiler_options() == {}


def test_the_cpu_flags_are_this_machines():
    flags = _compile.cpu_flags()
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        assert flags == frozenset()
        return
    assert ("avx512f" in flags) == (" avx512f" in text)


def test_an_xla_without_the_option_gets_none(fresh):
    assert _compile.accepted((("xla_cpu_prefer_vector_width", 512),))
    assert not _compile.accepted((("xla_cpu_no_such_option_anywhere", True),))
    fresh.setattr(_compile, "cpu_flags", lambda: frozenset({"avx512f"}))
    fresh.setattr(_compile, "VECTOR_WIDTH", {"xla_cpu_no_such_option_anywhere": 512})
    assert cfc_jax.compiler_options() == {}  # the program compiles with XLA's defaults instead


def test_512_bit_vectors_compute_the_same_full_model():
    # whatever this CPU: the option only changes the vector width LLVM is asked for. The full
    # model (the sincos, the conditionals, contact and friction) at its default step.
    p = cfc_jax.paper_params()

    def run(k_k):
        return cfc_jax.simulate(p.replace(k_k=k_k), "full", t_final=0.05, save_every=50).F_en

    lowered = jax.jit(jax.vmap(run)).lower(jnp.linspace(1e3, 3e4, 16))
    x = jnp.linspace(1e3, 3e4, 16)
    a = np.asarray(lowered.compile()(x))
    b = np.asarray(lowered.compile(dict(_compile.VECTOR_WIDTH))(x))
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-9)
    assert np.all(a[:, 1:] < 0)  # in contact, pressing (from zero force at t = 0)


def test_cfc_jax_jit_compiles_with_the_options(monkeypatch):
    seen = []
    real = jax.jit

    def spy(f, **kw):
        seen.append(kw.get("compiler_options"))
        return real(f, **kw)

    monkeypatch.setattr(_compile, "_jit_kwargs", lambda: {"compiler_options": {"xla_cpu_prefer_vector_width": 512}})
    monkeypatch.setattr(_compile.jax, "jit", spy)
    f = _compile.jit(lambda x: 2.0 * x)
    assert seen == []  # built at the first call, not when decorated
    assert float(f(jnp.float64(1.5))) == 3.0
    assert float(f(jnp.float64(2.5))) == 5.0
    assert seen == [{"xla_cpu_prefer_vector_width": 512}]
    assert f._cache_size() == 1
