"""Scenario files (TOML) and command-line overrides, resolved and validated before any work.

A scenario holds everything a run needs::

    model = "reduced"          # or "full"
    dtype = "float64"          # or "float32" (what --float32 sets)
    t_final = 10.0             # [s]
    dt = 0.001                 # [s], optional
    base = "paper"             # "paper" (section 5.2) or "case_study" (section 5.1)
    control_period = 1e-3      # [s], optional: the controller on a board (full model)
    sensor_period = 1e-4       # [s], optional
    delay = 0                  # sensor periods, optional
    seed = 0                   # noise key (with sigma_F or sigma_q > 0)
    chunk_size = 4096          # a sweep's combinations per chunk (what --chunk-size sets)

    [params]                   # any cfc_jax.Params field; see cfc_jax.UNITS
    k_k = 24000.0
    profile = "step"

    [grid]                     # sweep axes: a list, or "start:stop:count"
    k_k = "0:30000:64"
    k_e = [500.0, 1000.0, 2000.0]

    [optimize]
    gains = ["k_k", "k_c"]
    w_F = 1.0
    w_xi = 2.4e7
    steps = 15
    n_keys = 4                 # noise keys the expected cost averages over (noisy runs)

Every problem is a ``ScenarioError`` with one readable message (the CLI exits 2).
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np

from .._board import Board
from .._checks import InputError, suggest
from .._closed_loop import MODELS
from .._costs import AGGREGATES
from .._integrators import INTEGRATORS
from .._params import ARRAY_FIELDS, FIELDS, PROFILES, UNITS, Params, case_study_params, paper_params

BASES = {"paper": paper_params, "case_study": case_study_params}
# what the command computes in (``--float32`` sets "float32")
DTYPES = ("float64", "float32")
# "both" runs the two models side by side (simulate only)
MODEL_CHOICES = (*MODELS, "both")

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

TOP = {"model": str, "t_final": float, "dt": float, "base": str, "integrator": str, "dtype": str,
       # the controller on a board (full model; cfc_jax.simulate's settings of the same names)
       "control_period": float, "sensor_period": float, "delay": int, "seed": int,
       # a sweep's chunks (its store is keyed on them: recorded, so that a rerun resumes it)
       "chunk_size": int}
OPTIMIZE = {"gains": list, "w_F": float, "w_xi": float, "w_u": float, "t_start": float, "steps": int,
            "aggregate": str, "scenarios": dict, "n_keys": int}
SECTIONS = ("params", "grid", "optimize")


MAX_AXIS = 10**6


class ScenarioError(InputError):
    """A scenario that cannot run: unknown name, wrong type, bad value, bad file."""


def _close(name, choices):
    return suggest(name, tuple(choices))


# a scenario file is a few lines; a larger one is not one (a device such as /dev/zero never ends)
MAX_CONFIG_BYTES = 1 << 20


def load_toml(path: str) -> dict:
    try:
        if os.path.exists(path) and not os.path.isdir(path) and not os.path.isfile(path):
            raise ScenarioError(f"config file {path!r} is not a regular file.")
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
        if len(data) > MAX_CONFIG_BYTES:
            raise ScenarioError(f"config file {path!r} is larger than {MAX_CONFIG_BYTES // 1024} KiB: not a scenario.")
        return tomllib.loads(data.decode("utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"config file {path!r} does not exist.") from None
    except IsADirectoryError:
        raise ScenarioError(f"config file {path!r} is a directory, not a TOML file.") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(f"config file {path!r} is not UTF-8 text ({e.reason} at byte {e.start}).") from None
    except OSError as e:
        raise ScenarioError(f"config file {path!r} cannot be read: {e.strerror or e}.") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"config file {path!r} is not valid TOML: {e}.") from None


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax where it parses (numbers, strings, lists), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_axis(name: str, text) -> list:
    """Grid axis from ``start:stop:count``, ``a,b,c`` or a TOML list."""
    if isinstance(text, list):
        vals = text
    elif isinstance(text, str) and text.count(":") == 2:
        a, b, n = text.split(":")
        try:
            a, b, n = float(a), float(b), int(n)
        except ValueError:
            raise ScenarioError(f"grid axis {name}={text!r}: expected start:stop:count with numbers.") from None
        if n < 1:
            raise ScenarioError(f"grid axis {name}={text!r} is empty (count must be >= 1).")
        if n > MAX_AXIS:
            raise ScenarioError(f"grid axis {name}={text!r} has {n:,} values, more than {MAX_AXIS:,} per axis.")
        vals = np.linspace(a, b, n).tolist()
    elif isinstance(text, str):
        parts = [s for s in text.split(",") if s.strip()]
        try:
            vals = [float(s) for s in parts]
        except ValueError:
            raise ScenarioError(f"grid axis {name}={text!r}: expected numbers separated by commas.") from None
    elif isinstance(text, (int, float)) and not isinstance(text, bool):
        vals = [text]
    else:
        raise ScenarioError(f"grid axis {name}: expected a list or 'start:stop:count', got {text!r}.")
    if len(vals) == 0:
        raise ScenarioError(f"grid axis {name} is empty.")
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioError(f"grid axis {name} holds {v!r}: every value must be a finite number.")
    return [float(v) for v in vals]


def apply_set(scenario: dict, assignment: str) -> None:
    """Apply one ``--set name=value`` (top-level keys, ``Params`` fields, ``optimize.key``)."""
    if "=" not in assignment:
        raise ScenarioError(f"--set {assignment!r}: expected name=value.")
    name, text = (s.strip() for s in assignment.split("=", 1))
    value = parse_value(text)
    if name in TOP:
        scenario[name] = value
    elif name.startswith("optimize."):
        scenario.setdefault("optimize", {})[name.split(".", 1)[1]] = value
    elif name in FIELDS:
        scenario.setdefault("params", {})[name] = value
    else:
        raise ScenarioError(f"--set: unknown name {name!r}." + _close(name, (*TOP, *FIELDS)))


def resolve(raw: dict) -> dict:
    """Check every name, type and value; return the scenario with defaults filled in."""
    for k in raw:
        if k not in TOP and k not in SECTIONS:
            raise ScenarioError(f"unknown key {k!r} in the scenario." + _close(k, (*TOP, *SECTIONS)))
    for sec in SECTIONS:
        if sec in raw and not isinstance(raw[sec], dict):
            raise ScenarioError(f"[{sec}] must be a table (name = value lines under [{sec}]), got {raw[sec]!r}.")
    if "scenarios" in raw.get("optimize", {}) and not isinstance(raw["optimize"]["scenarios"], dict):
        raise ScenarioError(f"[optimize.scenarios] must be a table, got {raw['optimize']['scenarios']!r}.")
    scenario: dict = {"model": "reduced", "t_final": 10.0, "base": "paper", "integrator": "rk4", "dtype": "float64"}
    for k, typ in TOP.items():
        if k in raw:
            v = raw[k]
            if k == "dt" and v == "auto":  # a step inside the stability bound, picked by the run
                scenario[k] = v
                continue
            if typ is float:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ScenarioError(f"{k} must be a number, got {v!r}.")
                v = float(v)
                if not math.isfinite(v) or v <= 0:
                    raise ScenarioError(f"{k} must be a positive finite number of seconds, got {v!r}.")
            elif typ is int:
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ScenarioError(f"{k} must be a whole number >= 0, got {v!r}.")
                if v >= 2**63:  # (TOML's integers, and jax.random.key's seed, are signed 64-bit)
                    raise ScenarioError(f"{k} must be below 2**63, got {v!r}.")
            elif not isinstance(v, str):
                raise ScenarioError(f"{k} must be a string, got {v!r}.")
            scenario[k] = v
    for key, choices in (("model", MODEL_CHOICES), ("base", tuple(BASES)), ("integrator", tuple(INTEGRATORS)),
                         ("dtype", DTYPES)):
        if scenario[key] not in choices:
            raise ScenarioError(f"{key} must be one of {choices}, got {scenario[key]!r}." + _close(str(scenario[key]), choices))
    params = dict(raw.get("params", {}))
    for k, v in params.items():
        if k not in FIELDS:
            raise ScenarioError(f"unknown parameter {k!r}." + _close(k, FIELDS))
        if k == "profile":
            if v not in PROFILES:
                raise ScenarioError(f"profile must be one of {PROFILES}, got {v!r}." + _close(str(v), PROFILES))
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(f"parameter {k} [{UNITS[k]}] must be a number, got {v!r}.")
        else:
            params[k] = float(v)
    scenario["params"] = params
    params_obj = build_params(scenario)  # validates values, naming the field
    del params_obj
    grid = {}
    for k, v in raw.get("grid", {}).items():
        if k not in ARRAY_FIELDS:
            if k in FIELDS:  # (profile: a static choice, one program per profile)
                raise ScenarioError(f"grid axis {k!r} is a choice, not a number: sweep one {k} per run (--set {k}=...).")
            raise ScenarioError(f"grid names an unknown parameter {k!r}." + _close(k, ARRAY_FIELDS))
        grid[k] = parse_axis(k, v)
        try:
            build_params(scenario).replace(**{k: np.asarray(grid[k])})
        except ValueError as e:
            raise ScenarioError(f"grid axis {k}: {e}") from None
    scenario["grid"] = grid
    opt = dict(raw.get("optimize", {}))
    for k, v in opt.items():
        if k not in OPTIMIZE:
            raise ScenarioError(f"unknown optimize setting {k!r}." + _close(k, OPTIMIZE))
        typ = OPTIMIZE[k]
        if typ is float and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
            raise ScenarioError(f"optimize.{k} must be a finite number, got {v!r}.")
        if typ is float and k.startswith("w_") and v < 0:
            raise ScenarioError(f"optimize.{k} must be >= 0, got {v!r}.")
        if typ is int and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ScenarioError(f"optimize.{k} must be a positive integer, got {v!r}.")
        if typ is list and not (isinstance(v, list) and v and all(isinstance(g, str) for g in v)):
            raise ScenarioError(f"optimize.{k} must be a non-empty list of names, got {v!r}.")
    for g in opt.get("gains", []):
        if g not in ARRAY_FIELDS:
            raise ScenarioError(f"optimize.gains names an unknown parameter {g!r}." + _close(g, ARRAY_FIELDS))
    if opt.get("aggregate", "mean") not in AGGREGATES:
        raise ScenarioError(f"optimize.aggregate must be one of {AGGREGATES}, got {opt['aggregate']!r}.")
    if "scenarios" in opt:
        opt["scenarios"] = dict(opt["scenarios"])
    for k, v in opt.get("scenarios", {}).items():
        if k not in ARRAY_FIELDS:
            raise ScenarioError(f"optimize.scenarios names an unknown parameter {k!r}." + _close(k, ARRAY_FIELDS))
        opt["scenarios"][k] = parse_axis(f"optimize.scenarios.{k}", v)
        try:
            build_params(scenario).replace(**{k: np.asarray(opt["scenarios"][k])})
        except ValueError as e:
            raise ScenarioError(f"optimize.scenarios.{k}: {e}") from None
    sizes = {len(v) for v in opt.get("scenarios", {}).values()}
    if len(sizes) > 1:
        raise ScenarioError(f"optimize.scenarios lists must have one length, got lengths {sorted(sizes)}.")
    scenario["optimize"] = opt
    if "seed" in scenario and not noise_asked(scenario):
        raise ScenarioError(f"seed = {scenario['seed']} draws the measurement noise, and this scenario asks for none: "
                            "give sigma_F or sigma_q > 0 (the full model), or leave seed out.")
    return scenario


def noise_asked(scenario: dict) -> bool:
    """Whether the scenario asks for measurement noise: ``sigma_F`` or ``sigma_q`` > 0 in
    ``[params]``, the grid or the optimization's scenarios."""
    p = build_params(scenario)
    tables = [scenario.get("grid", {}), scenario.get("optimize", {}).get("scenarios", {})]
    return float(p.sigma_F) > 0 or float(p.sigma_q) > 0 or any(
        np.any(np.asarray(t.get(k, 0.0)) > 0) for t in tables for k in ("sigma_F", "sigma_q"))


def board_settings(scenario: dict) -> dict:
    """``simulate``'s board settings from a scenario: ``board = Board(control_period,
    sensor_period, delay)`` where the scenario names any of them and, when any noise is asked
    for (``sigma_F`` or ``sigma_q`` > 0 in ``[params]``, the grid or the optimization's
    scenarios), ``key = jax.random.key(seed)`` (seed 0 by default)."""
    named = {k: scenario[k] for k in ("control_period", "sensor_period", "delay") if k in scenario}
    if noise_asked(scenario) and not ({"control_period", "sensor_period"} & set(named)):
        raise ScenarioError("sigma_F or sigma_q > 0 draws measurement noise per sensor sample, and this scenario has "
                            "no sensors: give sensor_period (e.g. --set sensor_period=1e-4) with model = 'full', or "
                            "set sigma_F and sigma_q to 0.")
    kw = {"board": Board(**named)} if named else {}
    if noise_asked(scenario):
        kw["key"] = jax.random.key(int(scenario.get("seed", 0)))
    return kw


def build_params(scenario: dict) -> Params:
    base = BASES[scenario.get("base", "paper")]
    try:
        return base(**scenario.get("params", {}))
    except ValueError as e:
        raise ScenarioError(str(e)) from None


def to_toml(scenario: dict) -> str:
    """The resolved scenario as TOML (what ``--print-config`` shows and every output folder keeps)."""

    def val(v):
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return str(v)

    lines = [f"{k} = {val(scenario[k])}" for k in TOP if k in scenario]
    for sec in SECTIONS:
        body = scenario.get(sec) or {}
        flat = {k: v for k, v in body.items() if not isinstance(v, dict)}
        if flat:
            lines += ["", f"[{sec}]"] + [f"{k} = {val(v)}" for k, v in flat.items()]
        for k, v in body.items():
            if isinstance(v, dict) and v:
                lines += ["", f"[{sec}.{k}]"] + [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
