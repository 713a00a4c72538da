"""The package as users import it: ``from cfc_jax import *`` gives the public names and no
others, importing the package and its command line leaves matplotlib's backend alone, type
information ships, and the command line's choices are the library's."""

import os
import textwrap

from helpers import run_python

import cfc_jax

SURFACE = textwrap.dedent(
    """
    import matplotlib
    matplotlib.use("svg")
    import cfc_jax, cfc_jax._plots, cfc_jax.cli
    assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
    ns = {}
    exec("from cfc_jax import *", ns)
    assert "importlib" not in ns and "simulate" in ns and "settled" in ns
    assert all(hasattr(cfc_jax, n) for n in cfc_jax.__all__)
    print("ok")
    """
)


def test_package_surface():
    proc = run_python(SURFACE, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
    assert os.path.exists(os.path.join(os.path.dirname(cfc_jax.__file__), "py.typed"))
    assert cfc_jax.reduced_normal_rate.__module__ == "cfc_jax._closed_loop"
    from cfc_jax.cli import _scenario

    assert _scenario.MODEL_CHOICES[:-1] == tuple(cfc_jax.MODELS) and _scenario.AGGREGATES == ("mean", "worst", "cvar")
