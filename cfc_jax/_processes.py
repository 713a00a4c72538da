"""Sweeps past one process: the helpers ``sweep`` uses when ``jax.distributed`` runs.

After ``jax.distributed.initialize(...)`` (or ``cfc_jax.start_processes``, which also splits
each process's CPU into host devices) every process makes the same ``cfc_jax.sweep`` call.
The sweep divides its store's chunks among the processes, round by round: in each round
process ``i`` computes the ``i``-th chunk still missing on its own local devices, and then
one all-gather gives every process the round's results (JAX's CPU collectives:
``jax_cpu_collectives_implementation = "gloo"``, the default of jax 0.10, which
``start_processes`` sets where it is off). Process 0 alone reads and writes the store.

Why chunks by process index rather than one global batch sharded over a mesh of all
processes' devices:

* a chunk is the unit the store already resumes by, computed by the same compiled program
  whatever the process or device count, so the results equal a one-process sweep bit for
  bit and any later run (one process or many) resumes the store;
* no collective runs inside the compiled step, so the programs are the one-process ones and
  a slow or lost process costs at most the round in flight (what is stored is kept);
* the store needs no shared file system: process 0 writes it.

The rounds keep the processes in step (one gather per chunk of seconds of work); if a
process dies the others' next gather fails, they stop with an error that says so, and a rerun
of the same command (with any number of processes) computes only the missing chunks.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import sys

import jax
import numpy as np
from jax.experimental import multihost_utils

from ._checks import InputError, seconds, whole_number
from ._compile import max_host_devices, use_host_devices, use_loop_kernels


def start_processes(coordinator: str | None = None, num_processes: int | None = None,
                    process_id: int | None = None, host_devices: int | None = None, timeout: float = 300) -> None:
    """Join a multi-process run: ``host_devices`` CPU devices in this process (see
    ``use_host_devices``), then ``jax.distributed.initialize(coordinator, num_processes,
    process_id)``. With the three left ``None``, JAX detects a cluster launcher's
    environment (SLURM, Open MPI, ...). Must come before any JAX computation.

    ``timeout`` [s]: how long JAX waits for every process to join (its
    ``initialization_timeout``); past it, JAX aborts the process (a C++ fatal error, not an
    exception). Two processes given the same id abort the same way.

    Every argument is checked before anything starts; process 0 also checks that the
    coordinator's port is free on this machine (gRPC crashes on a port in use)."""
    timeout = seconds("timeout", timeout)
    if host_devices is not None:
        host_devices = whole_number("host_devices", host_devices, 1)
        if host_devices > max_host_devices():
            raise InputError(f"host_devices={host_devices:,} is more than {max_host_devices()} (8 per core of this "
                             "machine).")
    if (coordinator is None) != (num_processes is None) or (coordinator is None) != (process_id is None):
        raise InputError("give the coordinator (HOST:PORT), the number of processes and this process's id "
                         "together, or none of them (a cluster launcher's environment).")
    if num_processes is not None:
        num_processes = whole_number("num_processes", num_processes, 1)
        process_id = whole_number("process_id", process_id, 0)
        if process_id >= num_processes:
            raise InputError(f"process_id must be in 0 .. {num_processes - 1}, got {process_id}.")
        host, port = coordinator_address(coordinator)
        if process_id == 0:
            _check_port_free(host, port)
    use_loop_kernels()
    if host_devices is not None:
        use_host_devices(host_devices)
    if jax.config.jax_cpu_collectives_implementation in (None, "", "none"):
        # processes exchange results through CPU collectives; gloo ships with jaxlib
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes, process_id,
                               initialization_timeout=max(1, int(round(timeout))))


def coordinator_address(coordinator) -> tuple[str, int]:
    """``(host, port)`` of ``"HOST:PORT"``, the port a whole number in 1 .. 65535."""
    if not isinstance(coordinator, str) or coordinator.count(":") < 1:
        raise InputError(f"coordinator must be 'HOST:PORT' (e.g. '127.0.0.1:12345'), got {coordinator!r}.")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise InputError(f"coordinator must be 'HOST:PORT' with a port in 1 .. 65535, got {coordinator!r}.")
    return host.strip("[]"), int(port)


def _check_port_free(host: str, port: int) -> None:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as e:
        raise InputError(f"coordinator host {host!r} cannot be resolved: {e.strerror or e}.") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as gRPC binds: a port in TIME_WAIT is free, one that something listens on is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("", port) if family == socket.AF_INET else addr)
        except OSError:
            raise InputError(f"the coordinator's port {port} is in use on this machine: give another "
                             "(--coordinator HOST:PORT), or stop what holds it.") from None


def rank() -> tuple[int, int]:
    """``(process index, process count)``."""
    return jax.process_index(), jax.process_count()


class ProcessLost(RuntimeError):
    """Another process of a multi-process sweep stopped (killed, crashed, preempted)."""


def _gather(block: np.ndarray, broadcast: bool = False) -> np.ndarray:
    """``(n_proc, *block.shape)``: every process's ``block``, stacked by process index; or,
    with ``broadcast``, process 0's ``block`` (a sum with the others' zeros: exact for the
    integers moved here, and one copy of the memory, not ``n_proc``)."""
    try:
        with _stdout_to_stderr():
            if broadcast:
                # (the sum may widen the integers under x64: the values are the source's)
                return np.asarray(multihost_utils.broadcast_one_to_all(block)).astype(block.dtype)
            return np.asarray(multihost_utils.process_allgather(block, tiled=False))
    except Exception as e:  # gloo reports a lost peer as an XlaRuntimeError / ValueError
        raise ProcessLost(
            f"a process of this multi-process sweep stopped ({type(e).__name__}: {str(e).splitlines()[0][:200]}). "
            "The chunks finished so far are in the store; rerun the same command on every process (or in "
            "one) to compute the rest.") from None


@contextlib.contextmanager
def _stdout_to_stderr():
    # gloo announces its first connection on stdout; stdout is the CLI's summary (--json)
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def gather_bits(block: np.ndarray, broadcast: bool = False) -> np.ndarray:
    """All processes' float64 ``block`` (same shape everywhere), stacked by process index
    (or, with ``broadcast``, process 0's), moved as their bits (uint32 pairs), so nothing is
    rounded whatever JAX's dtype mode."""
    block = np.ascontiguousarray(block, dtype=np.float64)
    return np.ascontiguousarray(_gather(block.view(np.uint32), broadcast)).view(np.float64)


def broadcast_bits(block: np.ndarray) -> np.ndarray:
    """Process 0's float64 ``block`` on every process (same shape everywhere), bit for bit."""
    return gather_bits(block, broadcast=True)


def agree(text: str, what: str) -> None:
    """Refuse (on every process alike) when the processes do not all pass the same ``text``."""
    digest = np.frombuffer(hashlib.sha256(text.encode()).digest(), dtype=np.uint32).copy()
    all_ = _gather(digest)
    differ = [i for i in range(all_.shape[0]) if not np.array_equal(all_[i], all_[0])]
    if differ:
        raise InputError(f"the processes do not run the same {what}: process(es) {differ} differ from process 0 "
                         "(grid, parameters, model, step, chunk size, code, dtype, or loop kernels: XLA_FLAGS and "
                         "CFC_JAX_LOOP_KERNELS). Give every process the same command and environment.")


def _gather_one_device_each(block: np.ndarray) -> np.ndarray:
    """``(n_proc, *block.shape)`` like ``_gather``, moved through the first device of each
    process only: ``process_allgather`` lays its mesh out as ``(processes, local devices)``,
    which cannot be built (a reshape error) when the processes have different numbers of
    devices, the one thing this gather is for."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    n, me = jax.process_count(), jax.process_index()
    firsts = [min((d for d in jax.devices() if d.process_index == i), key=lambda d: d.id) for i in range(n)]
    mesh = Mesh(np.array(firsts), ("process",))
    mine = jax.device_put(block[None], firsts[me])
    stacked = jax.make_array_from_single_device_arrays((n, *block.shape), NamedSharding(mesh, PartitionSpec("process")),
                                                       [mine])
    everywhere = jax.jit(lambda x: x, out_shardings=NamedSharding(mesh, PartitionSpec()))(stacked)
    return np.asarray(everywhere.addressable_data(0))


def agree_devices() -> None:
    """Refuse (on every process alike) when the processes have different numbers of local
    devices: the chunks are split over the devices, so the processes' blocks would not match."""
    try:
        with _stdout_to_stderr():
            counts = _gather_one_device_each(np.array([len(jax.local_devices())], dtype=np.uint32))[:, 0].tolist()
    except Exception as e:
        raise ProcessLost(f"a process of this multi-process sweep stopped ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:200]}).") from None
    if len(set(counts)) > 1:
        each = ", ".join(f"process {i}: {c}" for i, c in enumerate(counts))
        raise InputError(f"the processes have different numbers of devices ({each}); give every process the same "
                         "--devices (host_devices).")


MESSAGE_BYTES = 1024


class ProcessStopped(RuntimeError):
    """Another process of a multi-process run stopped on an error that was not the user's input
    (a full disk, a fault): this one stops with it (the command line's exit code 1)."""


# the top bit of a shared message's length word: the error was the user's input (``InputError``)
_INPUT_FLAG = 1 << 31


def shared(fn, what: str, lead_only: bool = True):
    """Run ``fn()`` (on process 0 only, with ``lead_only``) and share the outcome: if it
    raised on any process, every process raises (the failing one its own exception, the
    others an ``InputError`` quoting it where it was the user's input, else a
    ``ProcessStopped``), so no process waits at a later gather for one that has given up.
    Returns ``fn()``'s value where it ran, else ``None``. In a one-process run it is ``fn()``."""
    idx, n = rank()
    if n == 1:
        return fn()
    err, out = None, None
    if idx == 0 or not lead_only:
        try:
            out = fn()
        except Exception as e:  # shared below, then raised again here
            err = e
    text = "" if err is None else f"{type(err).__name__}: {err}"
    raw = text.encode("utf-8")[: MESSAGE_BYTES - 4]
    buf = np.zeros(MESSAGE_BYTES // 4 + 1, dtype=np.uint32)
    buf[0] = 0 if err is None else (1 + len(raw)) | (_INPUT_FLAG if isinstance(err, InputError) else 0)
    buf.view(np.uint8)[4:4 + len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    all_ = _gather(buf)
    if err is not None:
        raise err
    for i in range(n):
        word = int(all_[i, 0])
        if word:
            length = word & (_INPUT_FLAG - 1)
            msg = all_[i].view(np.uint8)[4:4 + length - 1].tobytes().decode("utf-8", "replace")
            cls = InputError if word & _INPUT_FLAG else ProcessStopped
            raise cls(f"process {i} of this multi-process {what} stopped: {msg}")
    return out
