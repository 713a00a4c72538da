"""``cfc-jax``'s entry point: parse, run the subcommand, print its summary, map failures to
exit codes (2: the user's input, refused in one line before anything is written; 1: anything
else, with its traceback; 130: interrupted)."""

from __future__ import annotations

import os
import sys
import traceback
import warnings

from .._checks import InputError
from .._compile import use_loop_kernels
from .._io import CfcWarning, atomic_write, dumps
from .._processes import ProcessLost, ProcessStopped, shared
from ._commands import (
    check_process_args,
    info_cmd,
    is_lead,
    join_processes,
    optimize_cmd,
    precheck,
    prepare_out,
    scenario_from_args,
    set_precision,
    simulate_cmd,
    simulate_models,
    sweep_cmd,
)
from ._parser import build_parser
from ._reproduce import ScriptFailed, reproduce_cmd
from ._scenario import to_toml

COMMANDS = {"simulate": simulate_cmd, "sweep": sweep_cmd, "optimize": optimize_cmd}


def run_command(args) -> dict:
    """The summary of one subcommand: checks first, then the output folder, then the work."""
    if args.command == "info":
        return info_cmd(args)
    if args.command == "reproduce":
        set_precision(args)
        return reproduce_cmd(args)
    if args.command == "sweep":
        check_process_args(args)
        if not args.print_config:
            join_processes(args)  # before any JAX work, which reading the scenario may start
    raw, scenario = scenario_from_args(args)
    if args.command == "simulate":  # record what runs, so --config out/scenario.toml reruns it
        models = simulate_models(args, raw, scenario)
        scenario["model"] = models[0] if len(models) == 1 else "both"
        raw["model"] = scenario["model"]
    text = to_toml(scenario)
    if args.print_config:
        print(dumps(scenario, indent=2) if args.json else text, end="\n" if args.json else "")
        return {}
    set_precision(args, scenario)
    precheck(args, raw, scenario)
    if args.command == "sweep":  # process 0 alone writes --out; its refusal stops every process
        shared(lambda: prepare_out(args.out, text, args.force), "sweep")
    else:
        prepare_out(args.out, text, args.force)
    return COMMANDS[args.command](args, raw, scenario)


def _finish(args, summary: dict) -> None:
    if summary and args.command != "info" and is_lead():  # summary.json last: marks a finished run
        atomic_write(os.path.join(args.out, "summary.json"),
                     dumps({k: v for k, v in summary.items() if k != "text"}, indent=2, default=str) + "\n")


def _report(args, summary: dict) -> None:
    text = summary.pop("text", []) + [f"warning: {m}" for m in summary.get("warnings", [])]
    if getattr(args, "json", False):
        print(dumps(summary, indent=2, default=str))
    else:
        print("\n".join(text))


def main(argv=None) -> int:
    """Run ``cfc-jax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv = ["simulate", *argv]
    args = build_parser().parse_args(argv)
    use_loop_kernels()  # before any JAX work (no effect where it has started, as when a test calls main)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            summary = run_command(args)
        # Our own warnings (a scenario set aside, an optimization stopped early) are part of
        # the result and are reported with it; numpy's and matplotlib's are not the user's.
        ours = [str(w.message) for w in caught if issubclass(w.category, CfcWarning)]
        if ours:
            summary["warnings"] = ours
        _finish(args, summary)
    except InputError as e:  # the user's input: one line, nothing computed or written
        print(f"cfc-jax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, read-only, permissions: one line naming the file
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        print(f"cfc-jax {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    except ProcessLost as e:
        # another process died: this one's collectives are broken, and JAX's exit handler
        # would wait for the lost process (up to its heartbeat timeout); what was finished is stored
        print(f"cfc-jax {args.command}: error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(1)
    except (ScriptFailed, ProcessStopped) as e:  # a figure script's failure, another process's fault
        print(f"cfc-jax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\ncfc-jax {args.command}: interrupted; rerun the same command to continue from what was saved.",
              file=sys.stderr)
        return 130
    except Exception as e:  # a fault of cfc_jax's, not of the input: the whole traceback
        traceback.print_exc()
        print(f"cfc-jax {args.command}: internal error ({type(e).__name__}: {e}); the traceback is above. "
              "Please report it with the command.", file=sys.stderr)
        return 1
    if not summary:
        return 0
    _report(args, summary)
    return 0
