"""Files, provenance and progress: the one place that writes to disk or to the terminal.

- ``atomic_write``: every file the package writes goes through it. The data goes to a
  temporary file beside the target, is ``fsync``'ed, given the mode an ordinary
  ``open()`` would give (``0666 & ~umask``, so ``0644`` under the usual umask; ``mkstemp``
  alone gives ``0600``), renamed over the target, and the folder is ``fsync``'ed so the
  rename survives a power cut. A failure (disk full, read-only folder) removes the
  temporary file and re-raises.
- ``code_version``: the package version, the git commit of the source tree (with
  ``-dirty`` when it has uncommitted changes) and a hash of the package's own source
  files, recorded in every output folder and sweep manifest.
- ``Progress``: one progress line on stderr, shown only on a terminal by default.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import io
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable

from ._checks import InputError

_PKG = os.path.dirname(os.path.abspath(__file__))


class CfcWarning(RuntimeWarning):
    """A warning about a result (a scenario set aside, an optimization stopped early):
    the CLI reports these with the result."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str, data: bytes | str | Callable[[io.BufferedWriter], None]) -> None:
    """Write ``data`` (bytes, text, or a function writing to a binary file) to ``path`` atomically."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename durable; not every file system lets a folder be opened
        dfd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def check_folder(out: str, label: str) -> None:
    """A folder that can be made and written: a non-empty name, not a file, not under a
    file, writable. ``ValueError`` in one line starting with ``label`` otherwise."""
    if not out or not out.strip():
        raise InputError(f"{label.split('=')[0]} is empty; give a folder name.")
    if os.path.lexists(out) and not os.path.exists(out):
        raise InputError(f"{label} is a symbolic link to nothing (dangling, or a loop of links); remove it or "
                         "give another folder.")
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"{label} is a file, not a folder.")
    parent = os.path.abspath(out)
    while not os.path.exists(parent):
        if os.path.lexists(parent):
            raise InputError(f"{label}: {parent} is a symbolic link to nothing (dangling, or a loop of links).")
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise InputError(f"{label}: {parent} is a file, so no folder can be made under it.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{label}: {parent} is not writable.")


def json_safe(obj):
    """``obj`` with every non-finite float replaced by ``None`` (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy / jax scalars and arrays
        return json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps(obj, **kw) -> str:
    """Strict JSON (``NaN``/``inf`` become ``null``)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kw)


def write_json(path: str, obj, indent: int | None = 2) -> None:
    atomic_write(path, dumps(obj, indent=indent) + "\n")


def write_npz(path: str, **arrays) -> None:
    import numpy as np

    atomic_write(path, lambda f: np.savez(f, **arrays))


def _git(*args) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", _PKG, *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def package_version() -> str:
    """The installed package's version (``0.0.0+unknown`` in a source tree never installed)."""
    try:
        return importlib.metadata.version("cfc_jax")
    except importlib.metadata.PackageNotFoundError:
        return "0.0.0+unknown"


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over the package's own ``.py`` files (names and contents): what computed a result."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(_PKG)):
        if name.endswith(".py"):
            h.update(name.encode())
            with open(os.path.join(_PKG, name), "rb") as f:
                h.update(f.read())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """``{"version", "commit", "source_sha256", "jax", "jaxlib"}`` of the running code.

    ``commit`` is the git commit of the source tree the package is imported from, with
    ``-dirty`` appended when that tree has uncommitted changes to tracked files, or
    ``"unknown"`` for an installed copy outside git (``source_sha256`` still identifies it).
    """
    import jax
    import jaxlib

    commit = "unknown"
    top = _git("rev-parse", "--show-toplevel")
    if top and os.path.abspath(os.path.join(top, "cfc_jax")) == _PKG:
        sha = _git("rev-parse", "HEAD")
        if sha:
            dirty = _git("status", "--porcelain", "--untracked-files=no")
            commit = sha + ("-dirty" if dirty else "")
    return {"version": package_version(), "commit": commit, "source_sha256": source_hash(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__}


def version_text() -> str:
    """What an output folder's ``VERSION`` file holds."""
    c = code_version()
    return (f"cfc_jax {c['version']}\ncommit {c['commit']}\nsource_sha256 {c['source_sha256']}\n"
            f"jax {c['jax']}\njaxlib {c['jaxlib']}\n")


class Progress:
    """``label done/total (pct)  rate  ETA  extra`` on one line of stderr, for sweeps and
    optimizations alike.

    ``enabled=None`` shows it only when stderr is a terminal. ``update(done, skipped=True)``
    restarts the rate clock (work that was loaded, not computed). With the optional ``tqdm``
    installed (``pip install 'cfc_jax[progress]'``) the line is a ``tqdm.auto`` bar, so a
    notebook shows a proper widget (``enabled=None`` is tqdm's ``disable=None``: the same
    terminal-only rule); without it, the plain line below.
    """

    def __init__(self, total: int, enabled: bool | None, label: str, unit: str):
        self.total, self.label, self.unit = int(total), label, unit
        self.enabled = sys.stderr.isatty() if enabled is None else bool(enabled)
        self.t0 = time.perf_counter()
        self.done0: int | None = None
        self._open = False
        self._bar = None
        try:
            from tqdm.auto import tqdm
        except ImportError:
            return
        self._bar = tqdm(total=self.total, desc=label, unit=unit, file=sys.stderr, dynamic_ncols=True,
                         disable=None if enabled is None else not enabled)

    def update(self, done: int, skipped: bool = False, extra: str = "") -> None:
        if self._bar is not None:
            if skipped:  # loaded work: moves the bar, not the rate (counted from here on)
                self._bar.n = done
                if not self._bar.disable:  # (a disabled tqdm has no clock)
                    self._bar.initial = self._bar.last_print_n = done
                    self._bar.start_t = self._bar.last_print_t = time.time()  # tqdm's clock
            else:
                self._bar.update(done - self._bar.n)
            if extra:
                self._bar.set_postfix_str(extra, refresh=False)
            self._bar.refresh()
            return
        if self.done0 is None or skipped:
            self.done0, self.t0 = done, time.perf_counter()
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = (done - self.done0) / el if el > 0 and done > self.done0 else float("nan")
        left = (self.total - done) / rate if rate == rate and rate > 0 else float("nan")
        eta = "--:--" if left != left else f"{int(left // 60):d}:{int(left % 60):02d}"
        pct = 100.0 * done / max(self.total, 1)
        rs = "" if rate != rate else f"{rate:,.1f} {self.unit}/s"
        sys.stderr.write(f"\r{self.label} {done:,}/{self.total:,} {self.unit} ({pct:5.1f} %)  {rs}  ETA {eta}  {extra}   ")
        sys.stderr.flush()
        self._open = True
        if done >= self.total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            return
        if self.enabled and self._open:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self._open = False
