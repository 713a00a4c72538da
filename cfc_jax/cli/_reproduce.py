"""``cfc-jax reproduce``: every figure script of ``sweeps/`` into one folder, with an index."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from .._io import atomic_write
from ._commands import prepare_out
from ._parser import UsageError


class ScriptFailed(Exception):
    """A figure script exited with an error (exit code 1: not the user's input)."""


FIGURE_SCRIPTS = [
    ("fig14_full_model.py", "fig14", "Fig 14: full nonlinear model vs reduced model, section 5.2"),
    ("fig10_12_case_studies.py", "case_studies", "Figs 10-12: case studies of section 5.1 (k_k, k_c, 5 cm cavity)"),
    ("fig5_7_surfaces.py", "fig5_7", "Figs 5-7: steady position/force error surfaces, simulated vs closed form"),
    ("stability_map.py", "stability", "Stability map of the full model over (k_k, k_c, k_FV)"),
    ("optimize_gains.py", "optimize", "Gain optimization: paper case, robust case, Pareto front over Fig 7"),
    ("controller_board.py", "board", "The controller on a board: sampled control, noise, stiffness mismatch"),
]


def scripts_dir() -> str:
    """The folder of the figure scripts (``sweeps/``): installed beside the package, or the
    source checkout's."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for cand in (os.path.join(here, "sweeps"), os.path.join(os.path.dirname(here), "sweeps")):
        if os.path.isfile(os.path.join(cand, "fig14_full_model.py")):
            return cand
    raise UsageError("the figure scripts (sweeps/) are not installed; run from a source checkout "
                     "(pip install -e .) to use reproduce.")


def reproduce_cmd(args) -> dict:
    """Run every figure script into ``--out`` and write ``index.md``: per figure its files and key numbers."""
    scripts = scripts_dir()
    scn_text = "# cfc-jax reproduce: every figure with the scripts' defaults\n"
    if os.path.exists(os.path.join(args.out, "index.md")) and not args.force:
        raise UsageError(f"{args.out} already holds a reproduction (index.md); use another --out, or --force.")
    prepare_out(args.out, scn_text, args.force)
    rows = []
    for script, sub, what in FIGURE_SCRIPTS:
        out = os.path.join(args.out, sub)
        t0 = time.perf_counter()
        cmd = [sys.executable, os.path.join(scripts, script), "--out", out]
        if args.float32:
            cmd.append("--float32")
        if script in ("fig5_7_surfaces.py", "stability_map.py", "optimize_gains.py", "controller_board.py"):
            cmd.append("--quiet")
        if not args.quiet:
            print(f"[reproduce] {what} ...", file=sys.stderr, flush=True)
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            last = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()] or ["(no message)"]
            raise ScriptFailed(f"{script} failed with exit code {proc.returncode}: {last[-1].strip()} "
                               f"(rerun: {' '.join(cmd[1:])})")
        pngs = sorted(os.path.relpath(os.path.join(d, f), args.out) for d, _, fs in os.walk(out) for f in fs
                      if f.endswith(".png"))
        rows.append({"figure": what, "folder": sub, "png": pngs, "wall_s": round(time.perf_counter() - t0, 1),
                     "key_numbers": [ln.strip() for ln in proc.stdout.strip().splitlines() if ln.strip()][:6]})
    index = ["# cfc_jax: the paper's figures, reproduced", "",
             "| figure | files | key numbers | wall [s] |", "|---|---|---|---|"]
    for r in rows:
        files = "<br>".join(f"[{p}]({p})" for p in r["png"][:6])
        nums = "<br>".join(x.replace("|", "/") for x in r["key_numbers"][:4])
        index.append(f"| {r['figure']} | {files} | {nums} | {r['wall_s']} |")
    atomic_write(os.path.join(args.out, "index.md"), "\n".join(index) + "\n")
    summary = {"figures": rows, "index": os.path.join(args.out, "index.md")}
    lines = ["cfc_jax reproduce:"] + [f"  {r['figure']}: {len(r['png'])} PNG in {r['folder']}/ ({r['wall_s']} s)"
                                      for r in rows] + [f"wrote {summary['index']}"]
    summary["text"] = lines
    return summary
