"""Tables (a TOML file's, or any nested dict) validated into frozen dataclasses from their type hints.

A field declared with `setting()` is a key of its dataclass's table; its metadata holds the help text,
the unit and the range or choices, and, where a file spells it differently, the file's key and the
conversion from the file's unit (a tilt given in degrees for a field in radians). A dataclass with no
`setting()` field is a plain parameter table: every field is a key, checked by its type alone.

Types understood: bool, int, float, str, a tuple of numbers or strings, a nested dataclass (a nested
table, whose defaults are the enclosing field's default), and any of these or None. Anything else
needs `parse`. Errors are `SettingsError`s naming the dotted key and what was expected, without the
file: the caller, which knows the file, adds it.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

_SETTING = "setting"  # metadata key marking a field declared with setting()
_BOUNDS = (
    ("ge", ">=", float.__ge__),
    ("le", "<=", float.__le__),
    ("gt", ">", float.__gt__),
    ("lt", "<", float.__lt__),
)
_NAMES = {
    bool: "a boolean",
    int: "an integer",
    float: "a number",
    str: "a string",
    list: "an array",
    dict: "a table",
}


class SettingsError(ValueError):
    """A table that does not validate: "KEY: expected WHAT, got KIND VALUE"."""


def expected(key: str, what: str, value: Any = dataclasses.MISSING) -> SettingsError:
    """The error for `key`, whose value is not `what`."""
    if value is dataclasses.MISSING:
        return SettingsError(f"{key}: expected {what}")
    got = _NAMES.get(type(value), type(value).__name__)
    return SettingsError(f"{key}: expected {what}, got {got} {value!r}")


def setting(
    default: Any = dataclasses.MISSING,
    doc: str = "",
    *,
    unit: str | None = None,
    key: str | None = None,
    from_file: Callable[[Any], Any] | None = None,
    default_factory: Any = dataclasses.MISSING,
    **checks: Any,
) -> Any:
    """A dataclass field that a table may set.

    `unit`: of the value as the file gives it. `key`: the file's name for it (default: the field's);
    `from_file`: converts the checked file value to the field's (e.g. `math.radians`). `checks`: `ge`,
    `gt`, `le`, `lt` (numbers, in the file's unit), `choices`, `lengths` (arrays), `kind="path"` (a
    non-blank string), `match` (a regular expression a string must match) with `expected` (what the
    error says was expected; also for a nested table given as something else), and `parse(value, key)`
    for a value its type alone does not describe (returns the field's value or raises SettingsError).
    """
    meta = {_SETTING: True, "doc": doc, "unit": unit, "key": key, "from_file": from_file, **checks}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def help_text(meta: Mapping[str, Any]) -> str:
    """A setting's help text with its unit: "speed limit of planned trajectories (m/s)"."""
    doc = meta.get("doc", "")
    return f"{doc} ({meta['unit']})" if meta.get("unit") else doc


def table_keys(cls: type) -> dict[str, dataclasses.Field]:
    """The keys of `cls`'s table (the file's spelling), each with its field."""
    fs = [f for f in dataclasses.fields(cls) if f.init]
    declared = [f for f in fs if f.metadata.get(_SETTING)]
    return {(f.metadata.get("key") or f.name): f for f in (declared or fs)}


def field_docs(cls: type) -> dict[str, str]:
    """File key -> help text, for generated documentation."""
    return {k: help_text(f.metadata) for k, f in table_keys(cls).items()}


def from_table(
    cls: type,
    table: Any,
    where: str = "",
    base: Any = None,
    refused: Mapping[str, str] | None = None,
) -> Any:
    """`table` validated into a `cls`; keys it leaves out keep `base`'s values (default: `cls`'s defaults).

    `where`: the table's dotted key ("" at the top). `refused`: dotted keys that may never be given,
    each with the reason (a secret that belongs elsewhere).
    """
    if not isinstance(table, Mapping):
        raise expected(where, "a table", table)
    keys = table_keys(cls)
    hints = typing.get_type_hints(cls)
    for k in table:
        dotted = f"{where}.{k}" if where else k
        if refused and dotted in refused:
            raise SettingsError(f"{dotted}: {refused[dotted]}")
        if k not in keys:
            raise SettingsError(f"{dotted}: unknown key; expected one of {', '.join(sorted(keys))}")
    kwargs = {}
    for k, value in table.items():
        f = keys[k]
        dotted = f"{where}.{k}" if where else k
        inner = getattr(base, f.name) if base is not None else _default(f)
        kwargs[f.name] = _value(hints[f.name], value, dotted, f.metadata, inner, refused)
    if base is None:
        for k, f in keys.items():
            if f.name not in kwargs and _default(f) is dataclasses.MISSING:
                raise expected(f"{where}.{k}" if where else k, help_text(f.metadata) or "a value")
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except (TypeError, ValueError) as exc:  # the dataclass's own checks across its fields
        raise SettingsError(f"{where or cls.__name__}: {exc}") from None


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _value(hint: Any, value: Any, key: str, meta: Mapping[str, Any], inner: Any, refused) -> Any:
    if "parse" in meta:
        return meta["parse"](value, key)
    hint = _without_none(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise expected(key, meta.get("expected", "a table"), value)
        base = inner if dataclasses.is_dataclass(inner) else None
        return from_table(hint, value, key, base, refused)
    if typing.get_origin(hint) is tuple:
        out = _array(hint, value, key, meta)
    else:
        out = _scalar(hint, value, key, meta)
    if "choices" in meta and out not in meta["choices"]:
        raise expected(key, f"one of {', '.join(repr(c) for c in meta['choices'])}", value)
    convert = meta.get("from_file")
    return convert(out) if convert is not None else out


def _without_none(hint: Any) -> Any:
    """`X | None` -> X (a file has no null, so None is only ever a default); `str | Path` -> str."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
        if str in args:
            return str
        raise TypeError(f"no table form for {hint}; declare a parse function")
    return hint


def _scalar(hint: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    if hint is bool:
        if not isinstance(value, bool):
            raise expected(key, "true or false", value)
        return value
    if hint in (int, float):
        return _number(hint, value, key, meta)
    if hint is str:
        if not isinstance(value, str):
            raise expected(key, f"a string ({help_text(meta)})", value)
        if meta.get("kind") == "path" and not value.strip():
            raise expected(key, "a non-empty path", value)
        if "match" in meta and not re.match(meta["match"], value):
            raise expected(key, meta["expected"], value)
        return value
    raise TypeError(f"{key}: no table form for {hint}; declare a parse function")


def _number(hint: type, value: Any, key: str, meta: Mapping[str, Any]) -> int | float:
    integer = hint is int
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, int if integer else int | float):
        raise expected(key, kind, value)
    if not integer and not math.isfinite(value):
        raise expected(key, "a finite number", value)
    for name, sym, ok in _BOUNDS:
        if name in meta and not ok(float(value), float(meta[name])):
            raise expected(key, f"{kind} {sym} {meta[name]} ({help_text(meta)})", value)
    return hint(value)


def _array(hint: Any, value: Any, key: str, meta: Mapping[str, Any]) -> tuple:
    args = typing.get_args(hint)
    elem = args[0]
    lengths = meta.get("lengths") or (None if len(args) == 2 and args[1] is Ellipsis else (len(args),))
    what = {float: "numbers", int: "integers", str: "strings"}.get(elem)
    if what is None:
        raise TypeError(f"{key}: no table form for {hint}; declare a parse function")

    def ok(v: Any) -> bool:
        if elem is str:
            return isinstance(v, str)
        return not isinstance(v, bool) and isinstance(v, int if elem is int else int | float)

    if not isinstance(value, list) or not all(ok(v) for v in value):
        raise expected(key, f"an array of {what} ({help_text(meta)})", value)
    if lengths is not None and len(value) not in lengths:
        raise expected(key, f"{' or '.join(str(n) for n in lengths)} {what} ({help_text(meta)})", value)
    return tuple(elem(v) for v in value)
