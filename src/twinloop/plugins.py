"""What the layers above the core provide, found through entry points (the core never imports them).

Three groups, declared in pyproject.toml by whichever package provides the plugin (the core registers its own
engine, commands and benchmarks the same way, so there is one lookup path):

* `twinloop.engines`: name -> a `RunEngine` (`twinloop experiment --engine NAME`);
* `twinloop.commands`: name -> a `Command`, which adds the subcommand NAME to the CLI's subparsers;
* `twinloop.benchmarks`: name -> a benchmark function (keyword arguments -> one JSON-able dict with its `name`).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from twinloop.inprocess import MethodResult
    from twinloop.methods import MethodSpec
    from twinloop.scenario import Scenario

ENGINES = "twinloop.engines"
COMMANDS = "twinloop.commands"
BENCHMARKS = "twinloop.benchmarks"

# adds one subparser and sets its `fn` default: argparse.Namespace -> exit code
Command = Callable[[argparse._SubParsersAction], None]
Benchmark = Callable[..., dict]


class PluginError(LookupError):
    """An engine or benchmark asked for by a name nothing registered, or a registration of the wrong kind."""


@dataclass(frozen=True)
class RunRequest:
    """One (method, seed) run, as `twinloop experiment` hands it to an engine."""

    scenario: str  # the name or file as given (a stack's processes resolve it themselves)
    sc: Scenario  # resolved, scaled by time_scale
    spec: MethodSpec
    seed: int
    time_scale: float
    checkpoint_dir: Path  # Online saves its agents here, Offline loads them
    work_dir: Path  # the engine's own files (a stack's logs and outputs); created by the engine if it needs it
    progress: Callable[[float], None] | None = None  # simulated seconds done so far
    warmup_agents: bool = False  # Online also leaves its agents of the warm-up's end (an offline-warmup deploys them)


@dataclass(frozen=True)
class RunEngine:
    """What `--engine NAME` names: `run` turns one request into the records of that run."""

    run: Callable[[RunRequest], MethodResult]
    parallel: bool = True  # False: runs go one after another (each run uses every core by itself)


def _registered(group: str) -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=group)}


def _unknown(kind: str, names: list[str], known: list[str]) -> PluginError:
    listed = ", ".join(known) or "none (is the project installed? pip install -e .)"
    return PluginError(f"unknown {kind} {', '.join(map(repr, names))}; known {kind}s: {listed}")


def engine_names() -> list[str]:
    return list(_registered(ENGINES))


def load_engine(name: str) -> RunEngine:
    registered = _registered(ENGINES)
    if name not in registered:
        raise _unknown("engine", [name], list(registered))
    engine = registered[name].load()
    if not isinstance(engine, RunEngine):
        raise PluginError(f"engine {name!r} ({registered[name].value}) is not a twinloop.plugins.RunEngine")
    return engine


def commands() -> dict[str, Command]:
    return {name: ep.load() for name, ep in _registered(COMMANDS).items()}


def benchmark_names() -> list[str]:
    return list(_registered(BENCHMARKS))


def load_benchmarks(names: list[str]) -> dict[str, Benchmark]:
    """The benchmarks named (every registered one for an empty list), in the order asked for."""
    registered = _registered(BENCHMARKS)
    if unknown := [n for n in names if n not in registered]:
        raise _unknown("benchmark", unknown, list(registered))
    return {n: registered[n].load() for n in names or registered}
