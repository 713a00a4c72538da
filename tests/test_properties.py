"""Property-based tests over random valid parameter sets and surface profiles (hypothesis)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import USERS_XLA, enable_x64, run_python
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cfc_jax

PROFILES = ["step", "uniform", "cavity", "ramp", "sine"]

params_st = st.fixed_dictionaries(
    dict(
        k_k=st.floats(0.0, 5e4),
        k_c=st.floats(1.0, 2000.0),
        k_e=st.floats(100.0, 1e4),
        h=st.floats(-0.05, 0.01),
        k_FP=st.floats(0.2, 3.0),
        k_FV=st.floats(0.0, 0.05),
        x_defect=st.floats(0.221, 0.26),
        L_defect=st.floats(0.005, 0.05),
        w_edge=st.floats(1e-4, 5e-3),
        profile=st.sampled_from(PROFILES),
    )
)
RUN = dict(t_final=0.8, dt=5e-4, save_every=4, check_stability=False)


def _params(d):
    # t_c1 = 0: the tool moves at once and crosses the defect within the run
    return cfc_jax.case_study_params(t_c1=0.0, t_c2=5.0, **d)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(params_st)
def test_physical_invariants(d):
    p = _params(d)
    r = cfc_jax.simulate(p, **RUN)
    F, c_n, s = np.asarray(r.F_en), np.asarray(r.c_n), np.asarray(r.surface)
    if bool(r.diverged):
        # flagged with a time, NaN from then on
        assert np.isfinite(float(r.t_diverged))
        assert np.isnan(F[np.asarray(r.t) >= float(r.t_diverged)]).all()
        ok = np.asarray(r.t) < float(r.t_diverged) - 1e-9
    else:
        assert np.isfinite(F).all() and np.isfinite(c_n).all()
        ok = slice(None)
    assert (F[ok] <= 0).all()  # eq 57 sign: the surface only pushes
    contact = np.asarray(r.in_contact)[ok]
    assert (contact == (c_n[ok] < s[ok])).all()  # in_contact is penetration
    assert (F[ok][~contact] == 0).all() and (F[ok][contact] < 0).all()


DETERMINISM = r"""
import sys, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, cfc_jax
p = cfc_jax.case_study_params(t_c1=0.0, t_c2=5.0, profile="cavity", h=-0.03, L_defect=0.02, x_defect=0.235)
r = cfc_jax.simulate(p, t_final=0.8, dt=5e-4, save_every=4, check_stability=False)
np.savez(sys.argv[1], xi=np.asarray(r.xi), F_en=np.asarray(r.F_en), U_F=np.asarray(r.U_F))
"""


def test_deterministic_bit_for_bit_across_processes(tmp_path):
    # what resuming relies on: another process (another compilation of the same program,
    # other thread timings) gives the same bits, contact lost and regained included
    path = tmp_path / "other.npz"
    proc = run_python(DETERMINISM, path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    p = cfc_jax.case_study_params(t_c1=0.0, t_c2=5.0, profile="cavity", h=-0.03, L_defect=0.02, x_defect=0.235)
    r = cfc_jax.simulate(p, t_final=0.8, dt=5e-4, save_every=4, check_stability=False)
    c = np.asarray(r.in_contact)
    assert c.any() and not c.all()
    with np.load(path) as other:
        for k in ("xi", "F_en", "U_F"):
            np.testing.assert_array_equal(other[k], np.asarray(getattr(r, k)))


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(params_st, min_size=3, max_size=3), st.sampled_from(PROFILES))
def test_vmapped_equals_single_runs(ds, profile):
    ps = [_params({**d, "profile": profile}) for d in ds]
    fields = ("k_k", "k_c", "h", "k_e", "k_FP")
    cols = {f: jnp.stack([getattr(q, f) for q in ps]) for f in fields}
    base = ps[0]
    batch = jax.vmap(lambda c: cfc_jax.simulate(base.replace(**c), **RUN))(cols)
    for i, q in enumerate(ps):
        single = cfc_jax.simulate(base.replace(**{f: getattr(q, f) for f in fields}), **RUN)
        # not bit for bit: the batched program is vectorized over the batch and XLA may
        # contract multiply-adds differently there; the rounding difference grows along a
        # sensitive trajectory (seen: 1e-12 of the signal after 0.8 s). Mixing up batch
        # members or parameters gives differences of the signal's own size.
        scale = float(np.nanmax(np.abs(np.asarray(single.xi))))
        np.testing.assert_allclose(batch.xi[i], single.xi, rtol=1e-9, atol=1e-9 * scale)
        assert bool(batch.diverged[i]) == bool(single.diverged)


LONG = r"""
import resource, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, cfc_jax
p = cfc_jax.case_study_params(profile="sine", h=-0.004, x_defect=0.25, L_defect=0.02)
for n in (10_000, 1_000_000):
    r = cfc_jax.simulate(p, t_final=n * 1e-3, dt=1e-3, save_every=n // 1000)
    assert r.xi.shape == (1001,), r.xi.shape
    assert np.isfinite(np.asarray(r.xi)).all() and not bool(r.diverged)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, flush=True)
"""


@pytest.mark.slow
def test_long_run_is_finite_with_flat_memory():
    # 10^6 steps of the reduced model after 10^4, in one process: same saved size, and the
    # peak memory (ru_maxrss, kB) grows by less than 50 MB for 100x the steps
    proc = run_python(LONG, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rss = [int(v) for v in proc.stdout.split()[-2:]]
    assert rss[1] < rss[0] + 50 * 1024  # kB: less than 50 MB more for 100x the steps


@pytest.mark.slow
def test_float32_agrees_with_float64():
    # the README's claim: float32 holds the steady forces to ~1e-4 and xi to ~0.3 % (full model).
    # jax.enable_x64(False) runs the float32 library in this process as a process without x64
    # runs it (parameters built inside the context are float32 throughout).
    for m in ("reduced", "full"):
        with enable_x64(False):
            r32 = cfc_jax.simulate(cfc_jax.paper_params(), m, save_every=100)
            assert r32.xi.dtype == jnp.float32 and r32.t.dtype == jnp.float32
            xi32, F_err32, div32 = float(r32.xi[-1]), float(r32.F_err[-1]), bool(r32.diverged)
        r = cfc_jax.simulate(cfc_jax.paper_params(), m, save_every=100)
        assert r.xi.dtype == jnp.float64
        xi, F_err = float(r.xi[-1]), float(r.F_err[-1])
        assert not div32
        assert abs(xi32 - xi) < 5e-3 * abs(xi)
        assert abs(F_err32 - F_err) < 5e-4 * abs(F_err)


def _compiler_cases():
    """``{name: (function, args)}``: programs the suite compiles with loop emitters
    (tests/conftest.py): a contact lost and regained, the full model (its sincos), a reverse-mode
    gradient and a sweep's metrics (the board runs the same right-hand side)."""
    from cfc_jax._metrics import rollout_metrics

    p = cfc_jax.case_study_params(t_c1=0.0, t_c2=5.0, profile="cavity", h=-0.03, L_defect=0.02, x_defect=0.235)
    q = cfc_jax.paper_params()
    red = dict(t_final=0.8, dt=5e-4, check_stability=False)

    def cost(k):
        return jnp.mean(cfc_jax.simulate(p.replace(k_k=k[0], k_c=k[1]), **red).F_err ** 2)

    def metrics(k_k, k_c):
        return jax.vmap(lambda a, b: rollout_metrics(q.replace(k_k=a, k_c=b), model="reduced", integrator="rk4",
                                                     dt=1e-3, n_seg=100, save_every=10))(k_k, k_c)

    return dict(
        reduced=(lambda v: cfc_jax.simulate(v, save_every=4, **red), (p,)),
        full=(lambda v: cfc_jax.simulate(v, model="full", t_final=0.3, save_every=10), (q,)),
        grad=(jax.grad(cost), (jnp.array([p.k_k, p.k_c]),)),
        sweep=(metrics, (jnp.array([1e5, 1e6, 1e5, 1e6]), jnp.array([300.0, 300.0, 1000.0, 1000.0]))),
    )


@pytest.mark.slow
def test_the_tests_compiler_computes_what_users_get():
    # tests/conftest.py compiles the suite's programs with XLA's loop emitters and LLVM at -O0
    # (less than half the compile time); a user's process uses the default fusion emitters at
    # -O3, which contract multiply-adds into FMAs and round differently. What every other test
    # concludes holds for what users run only if the two compute the same to round-off: each
    # program, lowered once, compiled both ways.
    if "--xla_cpu_use_fusion_emitters=false" not in os.environ.get("XLA_FLAGS", ""):
        pytest.skip("this run compiles with the default emitters (CFC_JAX_TEST_DEFAULT_XLA=1 or XLA_FLAGS)")
    from cfc_jax._compile import compiler_options as _compiler_options

    # simulate compiles with cfc_jax.compiler_options() (512-bit vectors on AVX-512 CPUs), and
    # the sweep's program with options of its own (cfc_jax.compiler_options with the model and dtype)
    users = {**USERS_XLA, **cfc_jax.compiler_options()}
    sweep_users = {**USERS_XLA, **_compiler_options("reduced", jnp.float64)}
    # (the sweep's program as cfc_jax.sweep compiles it: with its own options only)
    cases = [(name, f, args, sweep_users if name == "sweep" else users) for name, (f, args) in _compiler_cases().items()]
    for name, f, args, options in cases:
        lowered = jax.jit(f).lower(*args)
        ours = lowered.compile()(*args)
        users = lowered.compile(options)(*args)
        if name == "reduced":
            assert users.in_contact.any() and not users.in_contact.all()  # contact lost and regained
        paths = jax.tree_util.tree_flatten_with_path(ours)[0]
        leaves = zip(paths, jax.tree_util.tree_leaves(users), strict=True)
        for (path, a), b in leaves:
            a, b = np.asarray(a), np.asarray(b)
            what = f"{name}, output {jax.tree_util.keystr(path)}"
            if a.dtype == bool:
                differ = a != b
                if what.endswith(".in_contact"):
                    # contact is a sign test on c_n - s: where the tool sits on the surface
                    # (the start touches it with zero force) the sign is that of round-off
                    differ &= np.abs(np.asarray(users.c_n) - np.asarray(users.surface)) > 1e-12
                assert not differ.any(), f"{what}: {np.flatnonzero(differ)}"
                continue
            finite = np.isfinite(b)
            np.testing.assert_array_equal(a[~finite], b[~finite], err_msg=what)  # NaN, inf where they were
            scale = np.abs(b[finite]).max(initial=0.0)
            # 1e-11 of the output's range, and 1e-13 (SI units) for signals that are round-off
            # around zero (U_F at rest is a difference of terms of order newtons)
            np.testing.assert_allclose(a[finite], b[finite], rtol=0, atol=1e-11 * scale + 1e-13, err_msg=what)
