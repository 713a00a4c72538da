"""The ``cfc-jax`` argument parser."""

from __future__ import annotations

import argparse
import sys

from .._checks import InputError, suggest
from ._scenario import MODEL_CHOICES

EXAMPLES = {
    "simulate": "cfc-jax simulate --out results --set k_k=12000 --set model=full",
    "sweep": "cfc-jax sweep --grid k_k=0:30000:64 --grid k_e=500,1000,2000 --out results/sweep",
    "optimize": "cfc-jax optimize --set optimize.w_xi=2.4e7 --set optimize.steps=10 --out results/opt",
    "reproduce": "cfc-jax reproduce --out paper_figures",
    "info": "cfc-jax info",
}


class UsageError(InputError):
    """A command line that cannot run (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (exit 2), like every other refusal."""

    def error(self, message):
        hint = ""
        if "invalid choice" in message and "'" in message:
            bad = message.split("'")[1]
            hint = suggest(bad, [c.strip(" '") for c in message.split("(choose from", 1)[-1].rstrip(")").split(",")])
        sys.stderr.write(f"{self.prog}: error: {message}.{hint} (see {self.prog} --help)\n")
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    """The ``cfc-jax`` argument parser: one subcommand each, with its options and an example."""
    ap = _Parser(
        prog="cfc-jax",
        description="Combined force control of a manipulator on a flexible surface with defects (JAX).",
        epilog="examples:\n  " + "\n  ".join(EXAMPLES.values()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="command")
    helps = {
        "simulate": "simulate a scenario (default: section 5.2 with both models), print the steady state, plot Fig 14",
        "sweep": "simulate a grid of parameter combinations (resumable), plot the steady error surface",
        "optimize": "optimize gains with L-BFGS on gradients through the rollouts (resumable)",
        "reproduce": "every paper figure into one folder, with an index of what each shows",
        "info": "versions, devices, dtype",
    }
    for name, text in helps.items():
        s = sub.add_parser(name, help=text, description=text, epilog=f"example: {EXAMPLES[name]}")
        if name == "info":
            s.add_argument("--json", action="store_true")
            continue
        s.add_argument("--out", default="results" if name != "reproduce" else "paper_figures", help="output folder")
        s.add_argument("--force", action="store_true", help="overwrite results already in --out")
        s.add_argument("--quiet", action="store_true", help="no progress display")
        s.add_argument("--json", action="store_true", help="print the summary as JSON")
        s.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
        if name == "reproduce":
            continue
        s.add_argument("--config", help="scenario file (TOML)")
        s.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                       help="override a scenario entry: a Params field, dt, t_final, model, base, "
                       "control_period, sensor_period, delay, seed (the board, full model), optimize.KEY")
        s.add_argument("--print-config", action="store_true", help="print the resolved scenario and exit")
        if name == "simulate":
            s.add_argument("--model", choices=MODEL_CHOICES, default=None,
                           help="model(s) to run (default: the scenario's, or both when it names none)")
        if name == "sweep":
            s.add_argument("--grid", action="append", default=[], metavar="NAME=AXIS",
                           help="grid axis as start:stop:count or a,b,c (repeatable)")
            s.add_argument("--chunk-size", type=int, default=None, metavar="N",
                           help="combinations per stored chunk, the unit a killed sweep resumes from (default 8192)")
            s.add_argument("--format", choices=("npz", "netcdf"), default="npz",
                           help="netcdf: also write sweep/result.nc (CF units; needs the xarray extra)")
            g = s.add_argument_group(
                "devices and processes",
                "one sweep over several processes (jax.distributed): run the same command in every process; "
                "process 0 writes --out")
            g.add_argument("--devices", type=int, default=None, metavar="N",
                           help="split this process's CPU into N JAX devices (cores) that share each chunk")
            g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0's coordinator")
            g.add_argument("--num-processes", type=int, metavar="N", help="number of processes")
            g.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0 .. N-1")
            g.add_argument("--join-timeout", type=float, default=None, metavar="S",
                           help="seconds to wait for every process to join (default 300, JAX's); then JAX aborts")
            g.add_argument("--cluster", action="store_true",
                           help="join the processes of a cluster launcher (SLURM, Open MPI, ...) that "
                           "jax.distributed detects from the environment")
    return ap
