"""The progress line of sweeps and optimizations: a tqdm bar when tqdm is installed, the
plain line otherwise; shown on a terminal only unless asked."""

import sys

import pytest

from cfc_jax._io import Progress


def _run(capsys, enabled):
    bar = Progress(4, enabled, "sweep", "combinations")
    bar.update(2, skipped=True)  # loaded from a store
    bar.update(3, extra="chunk 2")
    bar.update(4)
    bar.close()
    return capsys.readouterr().err


def test_tqdm_bar_when_installed(capsys):
    pytest.importorskip("tqdm")
    err = _run(capsys, True)
    assert "sweep" in err and "4/4" in err and "chunk 2" in err
    assert _run(capsys, None) == ""  # stderr is not a terminal here: the terminal-only rule


def test_plain_line_without_tqdm(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm", None)
    monkeypatch.setitem(sys.modules, "tqdm.auto", None)
    err = _run(capsys, True)
    assert "sweep 4/4 combinations" in err and "ETA" in err and err.endswith("\n")
    assert _run(capsys, None) == ""
