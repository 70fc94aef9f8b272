"""Graphs from TOML files: actors by import path with parameters, connections with policy and capacity.

name = "example"

[[actor]]
name = "imu"
type = "actors.examples:NoiseSource"     # module:Class, a runtime.Actor subclass
params = { rate_hz = 400.0, dim = 6 }     # keyword arguments of the class
restart = { kind = "on_failure", max_restarts = 3 }

[[connection]]
from = "imu.out"
to = "filter.samples"
policy = "drop_oldest"                    # block, drop_oldest or latest
capacity = 16
feedback = false                          # true closes a loop

[[watch]]
port = "filter.samples"
deadline_s = 0.1
"""

from __future__ import annotations

import importlib
import inspect
import math
import re
import sys
from pathlib import Path
from typing import Any

from runtime.actor import Actor
from runtime.graph import Graph, GraphError
from runtime.supervisor import RestartPolicy

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 on the vehicle
    import tomli as tomllib

_ACTOR_KEYS = {"name", "type", "params", "restart"}
_CONN_KEYS = {"from", "to", "policy", "capacity", "feedback"}
_WATCH_KEYS = {"port", "deadline_s", "failsafe"}


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise GraphError(f"{where}: unknown key(s) {extra}; expected some of {sorted(allowed)}")


def _require(table: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in table:
        raise GraphError(f"{where}: missing key {key!r}")
    value = table[key]
    if not isinstance(value, kind):
        expected = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise GraphError(f"{where}.{key}: expected {expected}, got {type(value).__name__} {value!r}")
    return value


# Packages a graph file may name actors from; checked before any import, since importing a module runs
# its code.
ACTOR_PACKAGES = ("actors", "sim")
_MODULE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def import_actor_class(path: str, where: str, packages: tuple[str, ...] = ACTOR_PACKAGES) -> type[Actor]:
    module_name, _, cls_name = path.partition(":")
    if not _MODULE_NAME.fullmatch(module_name) or not cls_name.isidentifier():
        raise GraphError(f"{where}.type: expected 'package.module:ClassName', got {path!r}")
    if module_name.split(".")[0] not in packages:
        raise GraphError(
            f"{where}.type: {path!r} is outside the actor packages; expected a module under "
            f"{' or '.join(packages)}"
        )
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise GraphError(f"{where}.type: cannot import module {module_name!r}: {exc}") from None
    cls = getattr(module, cls_name, None)
    if not (inspect.isclass(cls) and issubclass(cls, Actor)):
        raise GraphError(f"{where}.type: {path!r} is not a runtime.Actor subclass")
    return cls


def graph_from_dict(
    data: dict[str, Any], source: str = "<graph>", packages: tuple[str, ...] = ACTOR_PACKAGES
) -> Graph:
    """Build a graph from parsed TOML; every error names the file and the key."""
    _check_keys(data, {"name", "actor", "connection", "watch", "seed"}, source)
    graph = Graph(name=str(data.get("name", Path(source).stem)))
    for i, table in enumerate(data.get("actor", [])):
        where = f"{source}: actor[{i}]"
        _check_keys(table, _ACTOR_KEYS, where)
        name = _require(table, "name", str, where)
        where = f"{source}: actor {name!r}"
        cls = import_actor_class(_require(table, "type", str, where), where, packages)
        params = table.get("params", {})
        if not isinstance(params, dict):
            raise GraphError(f"{where}.params: expected a table of keyword arguments")
        try:
            inspect.signature(cls).bind(name, **params)
        except TypeError as exc:
            raise GraphError(f"{where}.params: {exc} (for {cls.__name__}{inspect.signature(cls)})") from None
        try:
            actor = cls(name, **params)
        except (TypeError, ValueError) as exc:
            raise GraphError(f"{where}.params: {exc}") from None
        restart = table.get("restart")
        try:
            policy = RestartPolicy.from_dict(restart, f"{where}.restart") if restart is not None else None
        except (TypeError, ValueError) as exc:
            raise GraphError(str(exc)) from None
        graph.add(actor, policy)
    for i, table in enumerate(data.get("connection", [])):
        where = f"{source}: connection[{i}]"
        _check_keys(table, _CONN_KEYS, where)
        capacity = table.get("capacity", 8)
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise GraphError(f"{where}.capacity: expected an integer >= 1, got {capacity!r}")
        feedback = table.get("feedback", False)
        if not isinstance(feedback, bool):
            raise GraphError(f"{where}.feedback: expected true or false, got {feedback!r}")
        policy = table.get("policy", "drop_oldest")
        if not isinstance(policy, str):
            raise GraphError(f"{where}.policy: expected a string, got {policy!r}")
        try:
            graph.connect(
                _require(table, "from", str, where),
                _require(table, "to", str, where),
                policy=policy,
                capacity=capacity,
                feedback=feedback,
            )
        except ValueError as exc:
            raise GraphError(f"{where}: {exc}") from None
    for i, table in enumerate(data.get("watch", [])):
        where = f"{source}: watch[{i}]"
        _check_keys(table, _WATCH_KEYS, where)
        deadline = _require(table, "deadline_s", (int, float), where)
        if isinstance(deadline, bool) or not (math.isfinite(deadline) and deadline > 0):
            raise GraphError(f"{where}.deadline_s: expected a finite number of seconds > 0, got {deadline!r}")
        failsafe = table.get("failsafe", True)
        if not isinstance(failsafe, bool):
            raise GraphError(f"{where}.failsafe: expected true or false, got {failsafe!r}")
        try:
            graph.watch(_require(table, "port", str, where), float(deadline), failsafe)
        except ValueError as exc:
            raise GraphError(f"{where}: {exc}") from None
    graph.order()  # refuse loops without a feedback connection now, not at run time
    return graph


def load_graph(path: str | Path) -> tuple[Graph, dict[str, Any]]:
    """Read a graph file; returns the graph and the raw table (for `seed` and other settings)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GraphError(f"graph file {path} does not exist") from None
    except UnicodeDecodeError as exc:
        raise GraphError(f"graph file {path}: not UTF-8 text (byte offset {exc.start})") from None
    except OSError as exc:
        raise GraphError(f"graph file {path}: cannot read it: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise GraphError(f"graph file {path}: not valid TOML: {exc}") from None
    return graph_from_dict(data, str(path)), data
