"""The ``cfc-jax`` command line (also ``python -m cfc_jax``).

Subcommands: ``simulate``, ``sweep``, ``optimize``, ``reproduce``, ``info``. Scenarios come
from TOML (``--config``, the format of ``cfc_jax.cli._scenario``) and ``--set name=value``;
every problem with the input is one message and exit code 2, before any computation. Every
output folder receives the resolved ``scenario.toml`` and the package version, so a result can
be rerun exactly. Modules: ``_parser`` (options), ``_scenario`` (files and overrides),
``_commands`` (the subcommands), ``_reproduce`` (the figure scripts), ``_main`` (exit codes).
"""

from ._main import main as main

__all__ = ["main"]
