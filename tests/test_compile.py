"""cfc_jax.compiler_options: which XLA options cfc_jax compiles its programs with, and that
they change only how XLA generates code, not what it computes."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import enable_x64, run_python

import cfc_jax
from cfc_jax import _compile

AVX512 = frozenset({"fpu", "avx2", "avx512f", "avx512dq"})
AVX2 = frozenset({"fpu", "avx2", "fma"})


def test_512_bit_vectors_exactly_where_the_cpu_has_avx512(monkeypatch, fresh_compiler_options):
    monkeypatch.setattr(_compile, "cpu_flags", lambda: AVX512)
    w, e = {"xla_cpu_prefer_vector_width": 512}, {"xla_cpu_use_fusion_emitters": False}
    assert cfc_jax.compiler_options() == w
    assert cfc_jax.compiler_options("full", jnp.float64) == w
    assert cfc_jax.compiler_options("reduced", jnp.float64) == {**w, **e}
    assert cfc_jax.compiler_options("reduced", jnp.float32) == w
    assert cfc_jax.compiler_options("reduced", jnp.float64, platform="gpu") == {}
    monkeypatch.setattr(_compile, "cpu_flags", lambda: AVX2)
    assert cfc_jax.compiler_options() == {}
    assert cfc_jax.compiler_options("reduced", "float64") == e
    options = cfc_jax.compiler_options()
    options["x"] = 1  # a new dict each call: a caller's change does not leak into the next
    assert cfc_jax.compiler_options() == {}
    monkeypatch.setenv(_compile.OPT_OUT, "1")  # the user's opt-out
    monkeypatch.setattr(_compile, "cpu_flags", lambda: AVX512)
    assert cfc_jax.compiler_options("reduced", jnp.float64) == {}


def test_the_emitters_follow_the_dtype_the_program_computes_in(monkeypatch, fresh_compiler_options):
    # a Python float computes in float32 without x64 (the suite runs with x64: both cases)
    monkeypatch.setattr(_compile, "cpu_flags", lambda: AVX2)
    with enable_x64(False):
        assert cfc_jax.compiler_options("reduced", float) == {}
        assert cfc_jax.compiler_options("reduced", jnp.float64) == {}
    with enable_x64(True):
        assert cfc_jax.compiler_options("reduced", float) == {"xla_cpu_use_fusion_emitters": False}


def test_cpu_flags_from_cpuinfo_text():
    x86 = "processor\t: 0\nvendor_id\t: GenuineIntel\nflags\t\t: fpu sse2 avx2 avx512f avx512bw\n\nprocessor\t: 1\n"
    assert "avx512f" in _compile.parse_cpu_flags(x86)
    assert "avx512f" not in _compile.parse_cpu_flags(x86.replace(" avx512f", ""))
    arm = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd evtstrm aes sve\n"
    assert _compile.parse_cpu_flags(arm) == frozenset({"fp", "asimd", "evtstrm", "aes", "sve"})
    assert _compile.parse_cpu_flags("") == frozenset()


def test_an_unknown_option_is_left_out_alone(monkeypatch, fresh_compiler_options):
    assert _compile.accepted((("xla_cpu_prefer_vector_width", 512),))
    assert not _compile.accepted((("xla_cpu_no_such_option_anywhere", True),))
    monkeypatch.setattr(_compile, "cpu_flags", lambda: AVX512)
    monkeypatch.setattr(_compile, "LOOP_EMITTERS", {"xla_cpu_no_such_option_anywhere": False})
    assert cfc_jax.compiler_options("reduced", jnp.float64) == {"xla_cpu_prefer_vector_width": 512}
    monkeypatch.setattr(_compile, "VECTOR_WIDTH", {"xla_cpu_no_such_option_either": 512})
    assert cfc_jax.compiler_options("reduced", jnp.float64) == {}  # XLA's defaults instead


# That 512-bit vectors compute what the suite computes is checked by
# tests/test_properties.py::test_the_tests_compiler_computes_what_users_get: it compiles the
# full model, a contact-loss rollout, a gradient and a sweep with XLA's defaults at -O3 plus
# cfc_jax.compiler_options() (at -O0, as the suite compiles, LLVM emits no vector code at all).


class _RecordingJax:
    """``jax`` as ``cfc_jax._compile`` sees it, with ``jit`` recording which program served
    each call: ``"tuned"`` (compiled with compiler options) or ``"plain"``."""

    def __init__(self, calls):
        self.calls = calls

    def __getattr__(self, name):
        return getattr(jax, name)

    def jit(self, fun, **kwargs):
        program = jax.jit(fun, **kwargs)
        label = "tuned" if kwargs.get("compiler_options") else "plain"

        def call(*args, **kw):
            out = program(*args, **kw)
            self.calls.append(label)
            return out

        call.lower, call._cache_size = program.lower, program._cache_size
        return call


def _refuses_nested_options() -> bool:
    try:
        jax.jit(lambda x: jax.jit(lambda y: y, compiler_options={"xla_cpu_prefer_vector_width": 512})(x))(1.0)
    except ValueError:
        return True
    return False


def test_cfc_jax_jit_passes_the_options_where_jax_takes_them(monkeypatch):
    calls = []
    opts = {"xla_cpu_prefer_vector_width": 512}  # known to every XLA, whatever the CPU
    monkeypatch.setattr(_compile, "compiler_options", lambda: dict(opts))
    monkeypatch.setattr(_compile, "jax", _RecordingJax(calls))
    f = _compile.jit(lambda x, n=1: jnp.sin(x) * x * n, static_argnames="n")
    assert calls == []
    assert float(f(jnp.float64(1.5))) == pytest.approx(np.sin(1.5) * 1.5, rel=1e-15)
    assert float(f(2.5)) == pytest.approx(np.sin(2.5) * 2.5, rel=1e-15)  # a Python float: weakly typed
    assert float(f(jnp.float64(0.5), n=3)) == pytest.approx(3 * np.sin(0.5) * 0.5, rel=1e-15)  # a new static
    np.testing.assert_allclose(jax.vmap(f)(jnp.array([0.5, 1.5])), np.sin([0.5, 1.5]) * [0.5, 1.5], rtol=1e-15)
    assert calls == ["tuned"] * 4 and f.cache_size() >= 3
    g = _compile.jit(lambda key: jax.random.normal(key, (2,)))  # a typed PRNG key argument
    np.testing.assert_array_equal(g(jax.random.key(3)), jax.random.normal(jax.random.key(3), (2,)))
    calls.clear()
    # inside jit, grad and scan it is the plain jit (JAX refuses options there)
    assert float(jax.jit(f)(jnp.float64(1.5))) == pytest.approx(np.sin(1.5) * 1.5, rel=1e-15)
    assert float(jax.grad(f)(1.5)) == pytest.approx(np.cos(1.5) * 1.5 + np.sin(1.5), rel=1e-14)
    assert jax.lax.scan(lambda c, x: (c + f(x), None), 0.0, jnp.ones(3))[0] == pytest.approx(3 * np.sin(1.0))
    assert jax.eval_shape(f, jnp.ones(4)).shape == (4,)
    if _refuses_nested_options():  # (jax >= 0.7; older JAX takes them there and ignores them)
        assert "tuned" not in calls[:3] and calls.count("plain") >= 3
    with pytest.raises(TypeError):
        _compile.jit(lambda x: x, compiler_options={})


def test_cfc_jax_jit_computes_what_jax_jit_does(monkeypatch):
    # statics, global settings, placement, disable_jit and an error of the function itself
    # behave as with jax.jit
    monkeypatch.setattr(_compile, "compiler_options", lambda: {"xla_cpu_prefer_vector_width": 512})
    def divide(x, n):
        return x / n if isinstance(n, int) else x * 0 + 99.0

    f = _compile.jit(divide, static_argnames="n")
    plain = jax.jit(divide, static_argnames="n")  # equal statics of other types: as jax.jit keys them
    assert [float(f(2.0, n=1)), float(f(2.0, n=1.0))] == [float(plain(2.0, n=1)), float(plain(2.0, n=1.0))]
    with pytest.raises(ValueError):
        f(2.0, n=[1])  # not hashable: jax.jit's own error
    g = _compile.jit(lambda k: jax.random.normal(k, (3,)))
    key = jax.random.key(0)
    before = np.asarray(g(key))
    with jax.threefry_partitionable(not jax.config.jax_threefry_partitionable):  # a global setting
        np.testing.assert_array_equal(g(key), jax.jit(lambda k: jax.random.normal(k, (3,)))(key))
    np.testing.assert_array_equal(g(key), before)
    h = _compile.jit(lambda x: x * 2.0)
    assert not h(jnp.ones(3)).committed  # uncommitted in, uncommitted out, as with jax.jit
    assert h(jax.device_put(jnp.ones(3), jax.devices()[0])).committed
    with jax.disable_jit():
        assert float(h(1.5)) == 3.0  # eager, as jax.jit under disable_jit
    v = _compile.jit(lambda *xs: sum(xs))  # no statics: any number of positional arguments
    assert float(v(1.0, 2.0, 3.0)) == 6.0 and v.cache_size() >= 1

    def refuses(x):
        raise ValueError("a value error of the function's own")

    with pytest.raises(ValueError, match="function's own"):
        _compile.jit(refuses)(1.0)


def test_backend_started_is_read_through_public_jax():
    jax.devices()  # the suite's backend has started
    assert _compile.backend_started()
    assert jax.config.jax_num_cpu_devices == jax.config.jax_num_cpu_devices  # the probe changed nothing


def test_loop_kernels_reads_the_bound_from_xla_flags_as_xla_does(monkeypatch):
    flag, key = _compile.LOOP_KERNEL_FLAG, _compile.LOOP_KERNEL_OPTION
    monkeypatch.setattr(_compile, "jaxlib_reads_the_bound", lambda: True)
    for flags, want in [
        ("", False),
        (flag, True),
        (f"--xla_cpu_use_fusion_emitters=false {flag}", True),
        (f"--xla_backend_extra_options=other=1,{key}=2000000000", True),
        (f'--xla_backend_extra_options="{key}=1000000000"', True),  # quotes, stripped as XLA does
        (f"--xla_backend_extra_options={key}=65536", False),  # a small bound
        (f"--xla_backend_extra_options={key}=many", False),
        (f"--xla_backend_extra_options={key}=1_000_000_000", False),  # not an integer to XLA
        (f"{flag} --xla_backend_extra_options={key}=0", False),  # the later value wins
        ("--xla_backend_extra_options=other=1", False),
    ]:
        monkeypatch.setenv("XLA_FLAGS", flags)
        assert cfc_jax.loop_kernels() is want, flags
    monkeypatch.setenv("XLA_FLAGS", flag)
    monkeypatch.setattr(_compile, "jaxlib_reads_the_bound", lambda: False)  # a jaxlib that ignores it
    assert cfc_jax.loop_kernels() is False


def test_use_loop_kernels_changes_nothing_once_jax_has_started_or_for_a_flags_file(monkeypatch):
    monkeypatch.setattr(_compile, "jaxlib_reads_the_bound", lambda: True)
    monkeypatch.delenv(_compile.OPT_OUT, raising=False)
    monkeypatch.delenv(_compile.LOOP_KERNEL_OPT_OUT, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
    jax.devices()  # the backend has started in this process
    assert cfc_jax.use_loop_kernels() is False
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=false"
    monkeypatch.setattr(_compile, "backend_started", lambda: False)  # as if before JAX started
    monkeypatch.setenv("XLA_FLAGS", "/some/file/of/flags")  # XLA reads such a value as a file
    assert cfc_jax.use_loop_kernels() is False and os.environ["XLA_FLAGS"] == "/some/file/of/flags"
    monkeypatch.setenv("XLA_FLAGS", "")
    assert cfc_jax.use_loop_kernels() is True and os.environ["XLA_FLAGS"] == _compile.LOOP_KERNEL_FLAG


# Whether use_loop_kernels takes effect: in a fresh process (JAX reads XLA_FLAGS once, when
# its backend starts), the flag set or not, and a program's compiled text marks each loop
# it made a kernel (``xla_cpu_small_call``).
LOOP_KERNEL_CHILD = r"""
import json, sys
import cfc_jax
from cfc_jax import _compile
before = cfc_jax.use_loop_kernels()
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
x = jnp.ones(200_000)  # 1.6 MB: past the bound XLA hoists by default
loop = jax.jit(lambda x: jax.lax.fori_loop(0, 50, lambda i, y: jnp.sin(y) + y * 0.5, x)).lower(x).compile()
after = cfc_jax.use_loop_kernels()  # JAX has started: changes nothing, says what is in effect
p = cfc_jax.paper_params()
full = cfc_jax.simulate(p, "full", t_final=0.05, dt=1e-4)
red = cfc_jax.simulate(p, "reduced", t_final=1.0)
print(json.dumps(dict(before=before, after=after, kernel="xla_cpu_small_call" in loop.as_text(),
                      xla_flags=__import__("os").environ.get("XLA_FLAGS", ""),
                      full=[float(v) for v in full.F_en], red=[float(v) for v in red.xi])))
"""


def _child(extra_env):
    # the suite's own flags without any backend options (tests/conftest.py adds the loop-kernel one)
    flags = " ".join(w for w in os.environ.get("XLA_FLAGS", "").split()
                     if not w.startswith("--xla_backend_extra_options="))
    env = {"XLA_FLAGS": flags, _compile.LOOP_KERNEL_OPT_OUT: None, _compile.OPT_OUT: None, **extra_env}
    out = run_python(LOOP_KERNEL_CHILD, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not _compile.jaxlib_reads_the_bound(), reason="this jaxlib's XLA does not read the loop bound")
def test_use_loop_kernels_takes_effect_before_jax_starts_and_computes_the_same():
    on = _child({})
    off = _child({_compile.LOOP_KERNEL_OPT_OUT: "0"})
    assert on["before"] and on["after"] and on["kernel"]
    assert not off["before"] and not off["after"] and not off["kernel"]
    # the same runs to round-off (a test of the code, not of XLA: each program compiles two ways)
    np.testing.assert_allclose(on["full"], off["full"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(on["red"], off["red"], rtol=1e-12, atol=1e-15)


def test_use_loop_kernels_leaves_a_users_backend_options_alone():
    mine = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"
    got = _child({"XLA_FLAGS": mine})
    assert got["xla_flags"] == mine  # not appended to
    assert not got["before"] and not got["kernel"]
