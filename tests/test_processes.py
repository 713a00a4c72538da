"""One sweep over several processes (jax.distributed on this machine's CPU, gloo collectives):
equal bit for bit to the one-process sweep, resumable after a process is killed."""

import json
import os
import signal
import sys
import time

import numpy as np
import pytest
from helpers import CLI, finish, free_port, launch, read_log, run_all, wait_while_running

import cfc_jax
from cfc_jax._metrics import METRIC_UNITS

METRICS = tuple(METRIC_UNITS)
GRID = {"k_k": [5000.0, 12000.0, 20000.0, 40000.0], "k_c": [200.0, 280.0, 330.0, 400.0, 500.0],
        "h": [0.0, 1e-3]}  # 40 combinations: 3 chunks of 16
T_FINAL = 1.0
CLI_GRID = ["--grid", "k_k=5000:40000:8", "--grid", "k_c=200:400:8"]  # 64 combinations: 4 chunks of 16

WORKER = """
import sys
import numpy as np
import cfc_jax
pid, n, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
cfc_jax.start_processes(f"127.0.0.1:{port}", n, pid)
import jax
jax.config.update("jax_enable_x64", True)
grid = {k: np.array(v) for k, v in GRID.items()}
res = cfc_jax.sweep(cfc_jax.paper_params(), grid, t_final=T_FINAL, chunk_size=16, progress=False,
                    out=out + "/store")
np.savez(f"{out}/result_{pid}.npz", processes=res.info["processes"], computed=res.info["computed"],
         **{k: getattr(res, k) for k in res.metrics})
"""


def _same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@pytest.fixture(scope="module")
def one_process():
    grid = {k: np.array(v) for k, v in GRID.items()}
    return cfc_jax.sweep(cfc_jax.paper_params(), grid, t_final=T_FINAL, chunk_size=16, progress=False)


@pytest.mark.slow
def test_three_processes_equal_one_process_on_every_process(tmp_path, one_process):
    script = tmp_path / "worker.py"
    script.write_text(f"GRID = {GRID!r}\nT_FINAL = {T_FINAL!r}\n" + WORKER)
    port = free_port()
    rcs = run_all([[sys.executable, str(script), str(i), "3", str(port), str(tmp_path)] for i in range(3)], tmp_path)
    assert rcs == [0, 0, 0], [read_log(tmp_path, i)[-2000:] for i in range(3)]
    for i in range(3):  # every process returns the whole result
        got = np.load(tmp_path / f"result_{i}.npz")
        assert int(got["processes"]) == 3 and int(got["computed"]) == 40
        for k in METRICS:
            assert _same_bits(got[k], getattr(one_process, k)), (i, k)
    # process 0 wrote the store; a one-process rerun finds every chunk and computes nothing
    again = cfc_jax.sweep(cfc_jax.paper_params(), {k: np.array(v) for k, v in GRID.items()}, t_final=T_FINAL,
                          chunk_size=16, progress=False, out=str(tmp_path / "store"))
    assert again.info["computed"] == 0
    assert _same_bits(again.xi_ss, one_process.xi_ss)


def _cli_args(out, *extra):
    return ["sweep", *CLI_GRID, "--set", "t_final=4", "--set", "dt=1e-4", "--chunk-size", "16", "--quiet", "--out", out,
            *extra]


def _cli(out, *extra):
    return [*CLI, *_cli_args(out, *extra)]


def _chunks(path):
    return sorted(f for f in os.listdir(path) if f.endswith(".npz")) if os.path.isdir(path) else []


@pytest.mark.slow
def test_cli_two_processes_killed_then_finished_by_rerun(tmp_path, capsys):
    """``cfc-jax sweep`` on two processes: process 1 is killed mid-sweep, process 0 stops
    with one line naming the cause, a two-process rerun computes only the missing chunks,
    and the result equals a one-process, one-device CLI sweep (run in this process) bit for bit."""
    out = str(tmp_path / "two")
    chunks = os.path.join(out, "sweep", "chunks")
    port = free_port()
    procs, logs = launch([_cli(out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                               "--process-id", str(i)) for i in range(2)], tmp_path)
    wait_while_running(procs[1], lambda: bool(_chunks(chunks)), timeout=180, poll=0.005)
    procs[1].send_signal(signal.SIGKILL)
    rcs = finish(procs, logs, timeout=120)
    kept = _chunks(chunks)
    assert 0 < len(kept) < 4, (kept, read_log(tmp_path, 0)[-2000:])  # killed mid-sweep
    assert rcs[0] == 1, read_log(tmp_path, 0)[-2000:]
    assert "a process of this multi-process sweep stopped" in read_log(tmp_path, 0)
    assert not os.path.exists(os.path.join(out, "summary.json"))

    def two(*extra):
        port = free_port()
        return run_all([_cli(out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                             "--process-id", str(i), *extra) for i in range(2)], tmp_path)

    assert two("--json") == [0, 0], read_log(tmp_path, 0)[-2000:]
    lead, other = (json.loads(read_log(tmp_path, i, "out")) for i in range(2))  # stdout is the JSON alone
    assert lead["computed"] == other["computed"] == 64 - 16 * len(kept)
    assert other["process"] == 1 and other["results_written_by"] == 0
    # a refusal on process 0 alone (the results are finished) stops both, at once, with exit 2
    t0 = time.time()
    assert two() == [2, 2]
    assert time.time() - t0 < 60
    assert "already holds these results" in read_log(tmp_path, 0)
    assert "process 0 of this multi-process sweep stopped" in read_log(tmp_path, 1)

    single = str(tmp_path / "one")
    from cfc_jax.cli import main

    assert main(_cli_args(single)) == 0, capsys.readouterr().err[-2000:]
    a = np.load(os.path.join(out, "sweep", "result.npz"))
    b = np.load(os.path.join(single, "sweep", "result.npz"))
    for k in a.files:
        if k.startswith("metric:"):
            assert _same_bits(a[k], b[k]), k


@pytest.mark.parametrize("extra, said", [
    (["--grid", "h=0,0.001"], ["the processes do not run the same sweep"] * 2),
    (["--devices", "2"], ["the processes have different numbers of devices (process 0: 1, process 1: 2)"] * 2),
    (["--chunk-size", "0"], ["process 1 of this multi-process sweep stopped: InputError: chunk_size must be a whole "
                             "number >= 1", "chunk_size must be a whole number >= 1"]),
])
def test_processes_that_disagree_are_refused(tmp_path, extra, said):
    """Process 1 given another grid, or a value that only it refuses while planning: both
    processes stop with exit 2 and one line, before any chunk (not process 0 left waiting)."""
    port = free_port()
    out = str(tmp_path / "o")
    cmds = [_cli(out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "0"),
            _cli(out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1", *extra)]
    assert run_all(cmds, tmp_path) == [2, 2], [read_log(tmp_path, i)[-1500:] for i in range(2)]
    for i in range(2):
        assert said[i] in read_log(tmp_path, i)
    assert not _chunks(os.path.join(out, "sweep", "chunks"))


@pytest.mark.parametrize("extra, msg", [
    (["--coordinator", "127.0.0.1:1"], "together"),
    (["--cluster", "--num-processes", "2"], "--cluster takes"),
    (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], "--process-id must be"),
    (["--devices", "0"], "--devices must be"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--print-config", "--coordinator", "127.0.0.1:1"], "together"),
])
def test_cli_process_options_refused(tmp_path, capsys, extra, msg):
    from cfc_jax.cli import main

    assert main(["sweep", *CLI_GRID, "--out", str(tmp_path / "o"), *extra]) == 2
    assert msg in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "o")
