"""One declarative validator for every input: mission files, drone.toml, CLI arguments.

A section of input is a dataclass. Its fields' *types* say what a value must be and the
optional ``setting(...)`` metadata adds constraints, so a field someone adds later is
checked by its declaration alone::

    @dataclass(frozen=True)
    class PlannerSection:
        policy: str = setting("bottleneck", nonempty=True)
        tick_s: float = setting(0.2, gt=0)        # a float: a finite number (not NaN/inf, not a bool)
        survey: bool = True                       # a bool: true or false, never the string "false"
        mode: Literal["a", "b"] = "a"             # one of these

    cfg = build(PlannerSection, table, path="planner", where=Where("drone.toml"))

Types: ``bool`` (a boolean), ``int`` (an integer, not a float or bool), ``float`` (an
integer or float, finite unless ``finite=False``), ``str``, ``Literal[...]``, ``X | None``
(None allowed), ``list[X]`` / ``tuple[X, ...]`` / ``tuple[X, Y]``, ``dict[str, X]``, a
nested dataclass (a table), ``Annotated[X, Rule(...)]``. Constraints (``Rule``): ``gt``,
``ge``, ``lt``, ``le``, ``finite``, ``choices``, ``pattern`` (full match), ``nonempty``,
``reserved`` (refused values), ``file`` (a string naming a regular file of at most
``max_bytes``, resolved against the input's folder), ``length`` (of an array).

Every problem is one line, ``FILE: FIELD: problem`` (``Where.error`` picks the exception
class of the layer that asks: geo's FieldError by default, ConfigError in companion).
``read_text`` reads an input file once, as UTF-8, refusing anything but a bounded regular
file (FIFOs, devices, /dev/zero behind a symlink); ``loads_toml`` / ``loads_json`` refuse
documents nested deeper than geo.limits.MAX_NESTING with one line instead of a
RecursionError. No asyncio, MQTT or MAVLink here: geo is the lowest layer.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import stat
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from geo.errors import FieldError
from geo.limits import MAX_NESTING, MAX_TEXT_FILE_BYTES

RULE = "geo.schema.rule"  # the dataclass field metadata key
MISSING: Any = dataclasses.MISSING


@dataclass(frozen=True)
class Rule:
    """Constraints on one value beyond its type (see the module docstring)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    finite: bool = True
    choices: tuple[Any, ...] | None = None
    pattern: str | None = None
    nonempty: bool = False
    reserved: tuple[str, ...] = ()
    file: bool = False
    max_bytes: int = MAX_TEXT_FILE_BYTES
    length: int | None = None
    doc: str = ""

    def merge(self, other: Rule) -> Rule:
        """This rule with ``other``'s non-default constraints on top."""
        base = Rule()
        changes = {
            f.name: getattr(other, f.name)
            for f in dataclasses.fields(other)
            if getattr(other, f.name) != getattr(base, f.name)
        }
        return dataclasses.replace(self, **changes)


def setting(default: Any = MISSING, *, default_factory: Any = MISSING, **rule: Any) -> Any:
    """A dataclass field with constraints: ``x: float = setting(1.0, gt=0, doc="...")``."""
    return field(default=default, default_factory=default_factory, metadata={RULE: Rule(**rule)})


def rule_of(f: dataclasses.Field) -> Rule:
    """The Rule declared on a dataclass field (an empty one when none)."""
    return f.metadata.get(RULE, Rule())


@dataclass(frozen=True)
class Where:
    """Where input came from: ``source`` names it in messages ("" for none), ``base_dir``
    resolves relative file names (None: as given, i.e. the working directory) and ``error``
    is the exception class raised: FieldError-like ``(source, field, problem)`` or any
    class taking one message."""

    source: str = ""
    base_dir: Path | None = None
    error: type[Exception] = FieldError

    def fail(self, field_: str, problem: str) -> Exception:
        if issubclass(self.error, FieldError):
            return self.error(self.source, field_, problem)
        return self.error(wording(self.source, field_, problem))


def wording(source: str, field_: str, problem: str) -> str:
    """The one error wording: ``FILE: FIELD: problem`` (parts that are empty left out)."""
    return ": ".join(p for p in (source, field_, problem) if p)


def kind(v: Any) -> str:
    """How a value's type reads in a message ("a string", "a table", "int", ...)."""
    return {
        dict: "a table",
        list: "an array",
        tuple: "an array",
        str: "a string",
        bool: "a boolean",
    }.get(type(v), type(v).__name__)


def _num(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


# -- one value ------------------------------------------------------------------------


def check(value: Any, typ: Any, rule: Rule = Rule(), *, name: str, where: Where = Where()) -> Any:
    """``value`` checked against type ``typ`` and ``rule``; returns it (ints made floats
    for float fields, nested dataclasses built, files resolved); raises ``where.fail``."""
    origin = typing.get_origin(typ)
    if origin is Annotated:
        base, *extras = typing.get_args(typ)
        for extra in extras:
            if isinstance(extra, Rule):
                rule = rule.merge(extra)
        return check(value, base, rule, name=name, where=where)
    if typ is Any:
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(typ)
        if value is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return check(value, rest[0], rule, name=name, where=where)
        for a in rest:  # the first alternative that accepts it
            try:
                return check(value, a, rule, name=name, where=where)
            except Exception:  # noqa: BLE001, S112 - try the next alternative
                continue
        raise where.fail(
            name, f"must be {' or '.join(_type_name(a) for a in rest)}, got {kind(value)} {value!r}"
        )
    if origin is Literal:
        rule = dataclasses.replace(rule, choices=typing.get_args(typ))
        typ = type(typing.get_args(typ)[0])
    if typ is bool:
        if not isinstance(value, bool):
            raise where.fail(name, f"must be true or false, got {kind(value)} {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise where.fail(name, f"must be an integer, got {kind(value)} {value!r}")
        _bounds(value, rule, name, where, integer=True)
        return _choices(value, rule, name, where)
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise where.fail(name, f"must be a number, got {kind(value)} {value!r}")
        value = float(value)
        if rule.finite and not math.isfinite(value):
            raise where.fail(name, f"must be finite, got {value}")
        if math.isnan(value):
            raise where.fail(name, "must be a number, got nan")
        _bounds(value, rule, name, where)
        return _choices(value, rule, name, where)
    if typ is str:
        if not isinstance(value, str):
            raise where.fail(name, f"must be a string, got {kind(value)} {value!r}")
        return _string(value, rule, name, where)
    if origin in (list, tuple) or typ in (list, tuple):
        return _array(value, typ, rule, name, where)
    if origin is dict or typ is dict:
        if not isinstance(value, dict):
            raise where.fail(name, f"must be a table, got {kind(value)}")
        args = typing.get_args(typ) or (str, Any)
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise where.fail(name, f"keys must be strings, got {kind(k)} {k!r}")
            out[k] = check(v, args[1], rule, name=f"{name}.{k}", where=where)
        return out
    if dataclasses.is_dataclass(typ) and isinstance(typ, type):
        if isinstance(value, typ):
            return value
        return build(typ, value, path=name, where=where)
    if isinstance(typ, type) and not isinstance(value, typ):
        raise where.fail(name, f"must be {_type_name(typ)}, got {kind(value)} {value!r}")
    return value


def _type_name(t: Any) -> str:
    return {
        bool: "true or false",
        int: "an integer",
        float: "a number",
        str: "a string",
        type(None): "none",
    }.get(t, getattr(t, "__name__", str(t)))


def _bounds(v: float, rule: Rule, name: str, where: Where, integer: bool = False) -> None:
    if integer and rule.ge is not None and rule.le is not None and not rule.ge <= v <= rule.le:
        raise where.fail(name, f"must be an integer in {_num(rule.ge)}..{_num(rule.le)}, got {v}")
    for bound, ok, word in (
        (rule.gt, lambda b: v > b, ">"),
        (rule.ge, lambda b: v >= b, ">="),
        (rule.lt, lambda b: v < b, "<"),
        (rule.le, lambda b: v <= b, "<="),
    ):
        if bound is not None and not ok(bound):
            raise where.fail(name, f"must be {word} {_num(bound)}, got {_num(v)}")


def _choices(v: Any, rule: Rule, name: str, where: Where) -> Any:
    if rule.choices is not None and v not in rule.choices:
        raise where.fail(name, f"must be one of {', '.join(map(str, rule.choices))}, got {v!r}")
    return v


def _string(v: str, rule: Rule, name: str, where: Where) -> str:
    if rule.nonempty and not v.strip():
        raise where.fail(name, f"must not be empty, got {v!r}")
    if rule.pattern is not None and v and not re.fullmatch(rule.pattern, v):
        raise where.fail(name, f"{v!r} must match {rule.pattern}")
    if v in rule.reserved:
        raise where.fail(name, f"{v!r} is reserved (not allowed: {', '.join(rule.reserved)})")
    _choices(v, rule, name, where)
    if rule.file and v:
        return str(regular_file(v, where=where, name=name, max_bytes=rule.max_bytes))
    return v


def _array(value: Any, typ: Any, rule: Rule, name: str, where: Where) -> Any:
    if not isinstance(value, list | tuple):
        raise where.fail(name, f"must be an array, got {kind(value)} {value!r}")
    args = typing.get_args(typ)
    if typing.get_origin(typ) is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise where.fail(name, f"must be an array of {len(args)}, got {len(value)} item(s)")
        elems = list(args)
    else:
        elems = [args[0] if args else Any] * len(value)
    if rule.length is not None and len(value) != rule.length:
        raise where.fail(name, f"must be an array of {rule.length}, got {len(value)} item(s)")
    inner = dataclasses.replace(rule, length=None)
    out = [
        check(v, t, inner, name=f"{name}[{i}]", where=where)
        for i, (v, t) in enumerate(zip(value, elems, strict=True))
    ]
    return tuple(out) if typing.get_origin(typ) is tuple or typ is tuple else out


# -- a section (dataclass) -----------------------------------------------------------


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def known_keys(table: Mapping[str, Any], allowed: Any, *, path: str, where: Where) -> None:
    """Unknown keys are errors (typos are caught): ``path.key: unknown key (allowed: ...)``."""
    allowed = tuple(allowed)
    for k in table:
        if k not in allowed:
            raise where.fail(
                f"{path}.{k}" if path else k, f"unknown key (allowed: {', '.join(allowed)})"
            )


def table_fields(cls: type) -> tuple[str, ...]:
    """Field names that may appear in input (``init`` fields not starting with ``_``)."""
    return tuple(
        f.name
        for f in dataclasses.fields(cls)
        if f.init and not f.name.startswith("_") and not f.metadata.get(RULE + ".internal")
    )


def build(
    cls: type, table: Any, *, path: str = "", where: Where = Where(), skip: tuple[str, ...] = ()
) -> Any:
    """An instance of dataclass ``cls`` from a parsed table: unknown keys refused, every
    given value checked by its field's type and rule, defaults for the rest. ``skip``: field
    names not taken from input (set by the caller)."""
    if not isinstance(table, Mapping):
        raise where.fail(path, f"must be a table, got {kind(table)}")
    names = tuple(n for n in table_fields(cls) if n not in skip)
    known_keys(table, names, path=path, where=where)
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for n in names:
        f = fields[n]
        if n not in table and f.default is MISSING and f.default_factory is MISSING:
            raise where.fail(f"{path}.{n}" if path else n, "missing")
    kwargs = {
        k: check(v, hints[k], rule_of(fields[k]), name=f"{path}.{k}" if path else k, where=where)
        for k, v in table.items()
    }
    try:
        return cls(**kwargs)
    except FieldError as exc:  # a check in __post_init__ (no file name there)
        raise where.fail(exc.field, exc.problem) from None
    except where.error as exc:  # the same in the caller's exception class: add the file name
        if not where.source or str(exc).startswith(f"{where.source}: "):
            raise
        raise where.fail("", str(exc)) from None


def validate(obj: Any, *, path: str = "", where: Where = Where()) -> None:
    """Check every field of dataclass instance ``obj`` by its declaration (for
    ``__post_init__``, so direct construction is checked too); converts in place (ints of
    float fields become floats, files are resolved)."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        if not f.init or f.name.startswith("_") or f.metadata.get(RULE + ".internal"):
            continue
        value = getattr(obj, f.name)
        new = check(
            value,
            hints[f.name],
            rule_of(f),
            name=f"{path}.{f.name}" if path else f.name,
            where=where,
        )
        if new is not value:
            object.__setattr__(obj, f.name, new)


def internal(default: Any = MISSING, *, default_factory: Any = MISSING) -> Any:
    """A dataclass field that is never read from input nor validated (e.g. a live object)."""
    return field(
        default=default,
        default_factory=default_factory,
        repr=False,
        metadata={RULE + ".internal": True},
    )


def describe(cls: type) -> list[tuple[str, str, str, str]]:
    """(name, type, default, constraints + doc) per input field: for reference tables."""
    hints = _hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.name not in table_fields(cls):
            continue
        r = rule_of(f)
        default = (
            repr(f.default)
            if f.default is not MISSING
            else "(table)"
            if f.default_factory is not MISSING
            else "required"
        )
        cons = [
            f"{w} {_num(b)}"
            for w, b in ((">", r.gt), (">=", r.ge), ("<", r.lt), ("<=", r.le))
            if b is not None
        ]
        cons += ["non-empty"] if r.nonempty else []
        cons += [f"one of {', '.join(map(str, r.choices))}"] if r.choices else []
        cons += ["a regular file"] if r.file else []
        cons += [r.doc] if r.doc else []
        rows.append(
            (
                f.name,
                _type_name(hints[f.name])
                if isinstance(hints[f.name], type)
                else str(hints[f.name]),
                default,
                "; ".join(cons),
            )
        )
    return rows


# -- files and documents ---------------------------------------------------------------


def regular_file(
    path: str | Path,
    *,
    where: Where = Where(),
    name: str = "",
    max_bytes: int = MAX_TEXT_FILE_BYTES,
) -> Path:
    """``path`` (relative ones against ``where.base_dir``) if it is a regular file (symlinks
    followed) of at most ``max_bytes``; one-line error otherwise. Nothing is opened."""
    p = Path(path).expanduser()
    if not p.is_absolute() and where.base_dir is not None:
        p = Path(where.base_dir) / p
    try:
        st = os.stat(p)
    except OSError as exc:
        raise where.fail(name, f"{path}: cannot read ({exc.strerror or exc})") from None
    if (problem := _irregular(st, max_bytes)) is not None:
        raise where.fail(name, f"{path}: {problem}")
    return p


def _irregular(st: os.stat_result, max_bytes: int) -> str | None:
    """Why a file with this stat may not be read as input (None when it may)."""
    if not stat.S_ISREG(st.st_mode):
        what = (
            "a directory"
            if stat.S_ISDIR(st.st_mode)
            else "a FIFO"
            if stat.S_ISFIFO(st.st_mode)
            else "a device"
            if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "a socket"
            if stat.S_ISSOCK(st.st_mode)
            else "not a file"
        )
        return f"is {what}, not a regular file"
    if st.st_size > max_bytes:
        return f"is {st.st_size} bytes; at most {max_bytes} allowed"
    return None


def read_text(
    path: str | Path,
    *,
    where: Where | None = None,
    name: str = "",
    max_bytes: int = MAX_TEXT_FILE_BYTES,
) -> str:
    """The text of a regular file of at most ``max_bytes``, read once, as UTF-8 (a byte-order
    mark is dropped). FIFOs are not waited on, devices not read. Errors name ``where.source``
    (default: the path itself) and ``name``."""
    p = Path(path).expanduser()
    if where is None:
        where = Where(str(path))
    if not p.is_absolute() and where.base_dir is not None:
        p = Path(where.base_dir) / p
    label = str(path) if name else ""

    def fail(problem: str) -> Exception:
        return where.fail(name, f"{label}: {problem}" if label else problem)

    try:  # O_NONBLOCK: opening a FIFO does not wait for a writer
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise fail(f"cannot read ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if (problem := _irregular(st, max_bytes)) is not None:
            raise fail(problem)
        chunks, size = [], 0
        while size <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise fail(f"cannot read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise fail(f"is more than {max_bytes} bytes")
    return decode(b"".join(chunks), where=where, name=name, label=label)


def decode(data: bytes, *, where: Where = Where(), name: str = "", label: str = "") -> str:
    """``data`` as UTF-8 text (a byte-order mark dropped); one line naming the bad byte."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        problem = f"is not UTF-8 text (byte {exc.start}: {data[exc.start : exc.start + 1]!r})"
        raise where.fail(name, f"{label}: {problem}" if label else problem) from None


def depth(doc: Any) -> int:
    """Deepest nesting of lists/dicts in a parsed document (iterative: no recursion)."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict | list | tuple):
            deepest = max(deepest, d)
            if d <= MAX_NESTING + 1:
                stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def _nesting(doc: Any, where: Where, name: str, max_depth: int) -> Any:
    if depth(doc) > max_depth:
        raise where.fail(name, f"nested more than {max_depth} levels deep")
    return doc


def loads_toml(
    text: str, *, where: Where = Where(), max_depth: int = MAX_NESTING
) -> dict[str, Any]:
    """Parse TOML; invalid or too deeply nested documents are one line."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise where.fail("", f"not valid TOML: {exc}") from None
    except RecursionError:
        raise where.fail("", f"nested more than {max_depth} levels deep") from None
    return _nesting(doc, where, "", max_depth)


def loads_json(
    text: str,
    *,
    where: Where = Where(),
    name: str = "",
    what: str = "JSON",
    max_depth: int = MAX_NESTING,
) -> Any:
    """Parse JSON; invalid or too deeply nested documents are one line."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise where.fail(name, f"{what}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except RecursionError:
        raise where.fail(name, f"{what}: nested more than {max_depth} levels deep") from None
    return _nesting(doc, where, name, max_depth)


# -- command-line arguments ---------------------------------------------------------------


def check_args(
    args: Any,
    spec: Mapping[str, tuple[Any, Rule]],
    *,
    error: type[Exception] = FieldError,
    flag: Callable[[str], str] | None = None,
) -> None:
    """Check parsed argparse ``args`` with the same rules: ``{"speedup": (float, Rule(gt=0))}``.
    The message names the option: ``--speedup: must be finite, got nan``."""
    where = Where("", None, error)
    flag = flag or (lambda n: "--" + n.replace("_", "-"))
    for name, (typ, rule) in spec.items():
        value = getattr(args, name)
        setattr(args, name, check(value, typ, rule, name=flag(name), where=where))
