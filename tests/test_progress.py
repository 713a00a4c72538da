"""The progress line of sweeps and optimizations: a tqdm bar when tqdm is installed, the
plain line otherwise; shown on a terminal only unless asked."""

import sys
import time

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


def test_loaded_work_does_not_count_in_the_rate(capsys):
    # 10^6 combinations loaded from a store in no time are not a rate of 10^6 per second
    pytest.importorskip("tqdm")
    bar = Progress(2_000_000, True, "sweep", "combinations")
    bar.update(1_000_000, skipped=True)
    # at least 20 ms for the 10 computed ones: their rate is then at most 500/s, while counting
    # the loaded 10^6 would show more than 1e5/s unless the update took over 10 s (without the
    # pause a fast machine can update in 98 us: 10 / 98 us = 1e5/s even for the computed ones)
    time.sleep(0.02)
    bar.update(1_000_010)
    shown = str(bar._bar)  # what the terminal shows: "... [elapsed<left, RATE combinations/s]"
    rate = shown.rsplit(", ", 1)[1].split("combinations/s")[0]
    assert rate == "?" or float(rate) < 1e5, shown  # 10 computed since the load
    bar.close()
    capsys.readouterr()
