"""A sweep's store on disk: the manifest, the chunks and the result, each written atomically.

A folder ``out`` holds ``manifest.json`` (the sweep's identity: grid, fixed parameters, step,
code, dtype), ``chunks/NNNNNN.npz`` (one per finished chunk, tagged with the identity's hash
and its index) and, at the end, ``result.npz``. A rerun with the same identity skips the
chunks already there; another identity, a damaged manifest or a foreign chunk is refused,
naming the file.
"""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np

from ._checks import InputError
from ._io import check_folder, write_json, write_npz

FORMAT = "cfc_jax.sweep/2"


def chunk_path(folder: str, index: int) -> str:
    """The file of chunk ``index`` in a store's ``chunks`` folder."""
    return os.path.join(folder, f"{index:06d}.npz")


def write_chunk(folder: str, index: int, ident_sha: str, columns: dict) -> None:
    """Chunk ``index``'s metrics ``{name: (n,) values}``, tagged with the sweep's identity."""
    write_npz(chunk_path(folder, index), identity_sha256=np.array(ident_sha), chunk_index=np.array(index), **columns)


def _file_path(path) -> str:
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise InputError(f"path must be a file path (a str or os.PathLike), got {path!r}.")
    return os.fspath(path)


def save_result(path: str, coords: dict, metrics: dict, closed_form: dict, units: dict, info: dict) -> None:
    """One self-describing ``.npz``: coordinates, metrics, closed forms, units, info."""
    path = _file_path(path)
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise InputError(f"{path} is a folder; give a file path such as {os.path.join(path, 'result.npz')}.")
    if not os.path.isdir(folder):
        raise InputError(f"{path}: the folder {folder} does not exist (or is a file).")
    arrays = {f"coord:{k}": v for k, v in coords.items()}
    arrays.update({f"metric:{k}": v for k, v in metrics.items()})
    arrays.update({f"closed_form:{k}": v for k, v in closed_form.items()})
    meta = json.dumps({"format": FORMAT, "units": units, "info": info, "order": list(coords)})
    write_npz(path, meta=np.array(meta), **arrays)


def load_result(path: str) -> tuple[dict, dict, dict, dict, dict]:
    """``(coords, metrics, closed_form, units, info)`` of a file ``save_result`` wrote."""
    path = _file_path(path)
    try:
        with open(path, "rb") as fh, np.load(fh) as z:
            meta = json.loads(str(z["meta"]))
            coords = {k: z[f"coord:{k}"] for k in meta["order"]}
            metrics = {k[7:]: z[k] for k in z.files if k.startswith("metric:")}
            cf = {k[12:]: z[k] for k in z.files if k.startswith("closed_form:")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise InputError(f"{path} is not a cfc_jax sweep result ({why_unreadable(e)}).") from None
    return coords, metrics, cf, meta["units"], meta["info"]


def why_unreadable(e: Exception) -> str:
    """What NumPy's refusal to load a file means here (its text for a file that is not an .npz
    archive speaks of pickled data and of loading it unsafely, which is no advice to give)."""
    if isinstance(e, ValueError) and "pickle" in str(e):
        return "it is not an .npz archive"
    if isinstance(e, KeyError):
        return f"it is an .npz archive without {e}"
    return f"{type(e).__name__}: {e}"


def read_chunk(path: str, ident_sha: str, n: int, index: int, names) -> dict:
    """A stored chunk, checked: written by this sweep, every metric, the right length."""
    why = None
    try:
        with open(path, "rb") as fh, np.load(fh) as z:
            if "identity_sha256" not in z.files or str(z["identity_sha256"]) != ident_sha:
                why = "it was written by another sweep"
            elif "chunk_index" not in z.files or int(z["chunk_index"]) != index:
                why = f"it holds chunk {int(z['chunk_index']) if 'chunk_index' in z.files else '?'}, not chunk {index}"
            else:
                out = {k: np.asarray(z[k]) for k in names if k in z.files}
                if len(out) != len(names) or any(v.shape != (n,) for v in out.values()):
                    why = f"it does not hold the {n} results of every metric"
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        why = f"it cannot be read ({why_unreadable(e)})"
    if why:
        raise InputError(f"chunk file {path} is damaged or foreign: {why}. Delete it (it is recomputed), "
                         "or rerun with force=True (--force) to recompute the sweep.")
    return out


def check_store_folder(out) -> None:
    """Refuse an ``out`` that cannot hold a sweep's store (a file, or a ``chunks`` that is a file)."""
    out = os.fspath(out)
    check_folder(out, f"out={out!r}")
    chunks = os.path.join(out, "chunks")
    if os.path.exists(chunks) and not os.path.isdir(chunks):
        raise InputError(f"{chunks} is a file; out={out!r} is not a cfc_jax sweep folder.")


def check_manifest(out: str, identity: dict) -> bool:
    """Refuse a store in ``out`` whose manifest holds another identity, naming what differs
    (read only: the command line asks before it writes anything); whether a manifest is there."""
    manifest = os.path.join(out, "manifest.json")
    if not os.path.exists(manifest):
        return False
    try:
        with open(manifest, encoding="utf-8") as f:
            old = json.load(f)
        old_id = old["identity"]
        if not isinstance(old_id, dict):
            raise TypeError("identity is not a table")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{manifest} is damaged or not a cfc_jax sweep manifest ({type(e).__name__}: {e}); "
                         "use another folder, or force=True (--force) to start over.") from None
    if old_id != identity:
        keys = sorted(k for k in set(old_id) | set(identity) if old_id.get(k) != identity.get(k))
        detail = []
        for k in keys:
            if k in ("grid", "fixed", "code"):
                a, b = old_id.get(k, {}), identity.get(k, {})
                names = sorted(n for n in set(a) | set(b) if a.get(n) != b.get(n))
                detail.append(f"{k} ({', '.join(names)})")
            else:
                detail.append(f"{k} ({old_id.get(k)!r} there, {identity.get(k)!r} now)")
        hint = ""
        if "xla_loop_kernels" in keys:
            setting = ("on (cfc_jax.use_loop_kernels() before any JAX work)" if old_id.get("xla_loop_kernels")
                   else "off (CFC_JAX_LOOP_KERNELS=0 in the environment)")
            hint = f" To resume it, compile as it was: loop kernels {setting}."
        raise InputError(
            f"{out} holds a different sweep: it differs in {'; '.join(detail)}.{hint} "
            "Use another folder, or force=True (--force) to start over."
        )
    return True


def open_store(out: str, identity: dict, n_chunks: int, total: int, code: dict, force: bool, units: dict) -> str:
    """The store's ``chunks`` folder, made where it is new; ``force`` empties it first. A
    manifest of another identity is refused, naming what differs."""
    os.makedirs(out, exist_ok=True)
    manifest = os.path.join(out, "manifest.json")
    chunk_dir = os.path.join(out, "chunks")
    if force:
        for name in (os.listdir(chunk_dir) if os.path.isdir(chunk_dir) else []):
            if name.endswith(".npz"):
                os.unlink(os.path.join(chunk_dir, name))
        for name in ("manifest.json", "result.npz"):
            if os.path.exists(os.path.join(out, name)):
                os.unlink(os.path.join(out, name))
    if not check_manifest(out, identity):
        write_json(manifest, {"identity": identity, "n_chunks": n_chunks, "n_combinations": total,
                              **units,
                              "provenance": code}, indent=1)
    os.makedirs(chunk_dir, exist_ok=True)
    return chunk_dir
