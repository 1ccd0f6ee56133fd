"""Config helpers shared by every component: JSON round trips of frozen dataclasses, and CLI flags
built from a dataclass's fields, their help from its docstring (so the CLI never keeps a second
list of options or of their meanings)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence, TypeVar

T = TypeVar("T")


def to_dict(cfg: Any) -> dict:
    """A (nested) dataclass -> a JSON-serialisable dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def from_dict(cls: type[T], data: dict) -> T:
    """Inverse of ``to_dict``: nested dataclasses and tuples are rebuilt from their annotations.

    Unknown keys raise ValueError (a config value is never silently ignored). A key that names a
    property of ``cls`` (a size derived from a field that an older version saved as a field, e.g.
    PolicyConfig.object_dim) is accepted when it equals the rebuilt config's property, and raises
    ValueError otherwise."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    derived = {k for k in set(data) - names if isinstance(getattr(cls, k, None), property)}
    unknown = set(data) - names - derived
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}; known: {sorted(names)}")
    cfg = cls(**{name: _coerce(hints[name], data[name]) for name in set(data) & names})
    for name in sorted(derived):
        if getattr(cfg, name) != data[name]:
            raise ValueError(f"{cls.__name__}: saved {name}={data[name]!r} disagrees with the "
                             f"config's {name}={getattr(cfg, name)!r} (derived from its fields)")
    return cfg


def _coerce(tp, value):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return from_dict(tp, value)
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v) for v in value)
        return tuple(_coerce(a, v) for a, v in zip(args, value))
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        for a in typing.get_args(tp):
            if dataclasses.is_dataclass(a) and isinstance(value, dict):
                return from_dict(a, value)
            if typing.get_origin(a) is tuple and isinstance(value, list):
                return _coerce(a, value)
        return value
    return value


def save_json(cfg: Any, path: str | Path) -> Path:
    """Write ``cfg`` (a dataclass) as JSON, atomically (dexjax.results.atomic_write_text)."""
    from dexjax.results import atomic_write_text  # it imports this module

    return atomic_write_text(path, json.dumps(to_dict(cfg), indent=2) + "\n")


def load_json(cls: type[T], path: str | Path) -> T:
    return from_dict(cls, json.loads(Path(path).read_text()))


def check_positive_ints(obj: Any, *names: str) -> None:
    """Raise ValueError unless each field ``names`` of ``obj`` (a config dataclass) is an int
    >= 1 (bool is not an int here). The message names the class, the field and the value:
    ``"TrainConfig.steps must be a positive int, got 0"``."""
    for name in names:
        v = getattr(obj, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{type(obj).__name__}.{name} must be a positive int, got {v!r}")


class UsageError(ValueError):
    """A bad command line (a flag's value, a missing or contradictory input): the CLI prints its
    message as one line and exits with code 2."""


def attribute_docs(cls: type) -> dict[str, str]:
    """Field name -> its entry in the "Attributes:" section of dataclass ``cls``'s docstring, on
    one line. Entries are ``name: text`` lines (continuation lines indented deeper); ``a, b: text``
    documents several fields, and ``a: text; b: text`` two in one entry. Undocumented fields are
    absent."""
    lines = (cls.__doc__ or "").expandtabs().splitlines()
    start = next((i + 1 for i, line in enumerate(lines) if line.strip() == "Attributes:"),
                 len(lines))
    entries: list[list[str]] = []
    indent = None
    for line in lines[start:]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth < indent:
            break
        if depth == indent:
            entries.append([])
        entries[-1].append(line.strip())
    fields = {f.name for f in dataclasses.fields(cls)}
    docs: dict[str, str] = {}
    for entry in entries:
        text = " ".join(entry)
        heads = [m for m in _ENTRY_HEAD.finditer(text) if set(_names(m.group(1))) <= fields]
        for m, end in zip(heads, [h.start() for h in heads[1:]] + [len(text)]):
            docs.update(dict.fromkeys(_names(m.group(1)), text[m.end():end].strip()))
    return docs


_ENTRY_HEAD = re.compile(r"(?:^|;\s+)(\w+(?:,\s*\w+)*):\s+")
"""The start of an entry (or of a second one after ``;``): ``name:`` or ``a, b:``."""


def _names(group: str) -> list[str]:
    return [n.strip() for n in group.split(",")]


def add_dataclass_args(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    prefix: str = "",
    base: Any = None,
    choices: Mapping[tuple[type, str], Sequence[str]] | None = None,
) -> None:
    """Add one ``--<prefix><field>`` flag per scalar or tuple field of ``cls``; nested dataclasses
    add ``--<prefix><field>.<subfield>``. An unset flag is None, so it changes nothing
    (``dataclass_from_args``).

    Each flag's help is the field's entry in the docstring (``attribute_docs``) and its default:
    the value in ``base`` (an instance of ``cls``; default: the fields' defaults). ``choices``
    maps (dataclass, field name) to the values a field accepts: its flag lists and checks them.
    """
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    choices = choices or {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        flag = "--" + (prefix + f.name).replace("_", "-")
        dest = (prefix + f.name)
        default = _field_default(f) if base is None else getattr(base, f.name)
        if dataclasses.is_dataclass(tp):
            nested = None if default is dataclasses.MISSING else default
            add_dataclass_args(parser, tp, f"{prefix}{f.name}.", nested, choices)
            continue
        text = " ".join(filter(None, [docs.get(f.name, ""), _default_text(default)]))
        kwargs = dict(dest=dest, default=None, help=text.replace("%", "%%"))
        origin = typing.get_origin(tp)
        if tp is bool:
            parser.add_argument(flag, type=_parse_bool, metavar="BOOL", **kwargs)
        elif origin is tuple:
            args = [a for a in typing.get_args(tp) if a is not Ellipsis]
            parser.add_argument(flag, type=args[0] if args else str, nargs="+", **kwargs)
        elif _scalar(tp) is not None:  # int, float, str, or one of them | None (None unsettable)
            parser.add_argument(flag, type=_scalar(tp), choices=choices.get((cls, f.name)),
                                **kwargs)


def _scalar(tp) -> type | None:
    """int, float or str for a field of that type or that type | None; None otherwise."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        tp = args[0] if len(args) == 1 else None
    return tp if tp in (int, float, str) else None


def _field_default(f: dataclasses.Field) -> Any:
    """A field's default value, or dataclasses.MISSING when it has none."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def _default_text(value: Any) -> str:
    """The help's note of a flag's default, ``value`` written as it is typed ("" without one)."""
    if value is dataclasses.MISSING:
        return ""
    if isinstance(value, bool):
        shown = str(value).lower()
    elif isinstance(value, tuple):
        shown = " ".join(map(str, value)) or "()"
    else:
        shown = str(value) if value != "" else '""'
    return f"(default: {shown})"


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def dataclass_from_args(base: T, args: argparse.Namespace, prefix: str = "") -> T:
    """``base`` with every flag added by ``add_dataclass_args`` that the user set replaced. A value
    the config refuses (its ValueError) raises UsageError with the config's message."""
    changes = {}
    hints = typing.get_type_hints(type(base))
    for f in dataclasses.fields(base):
        value = getattr(base, f.name)
        if dataclasses.is_dataclass(hints[f.name]):
            changes[f.name] = dataclass_from_args(value, args, prefix=f"{prefix}{f.name}.")
            continue
        given = getattr(args, prefix + f.name, None)
        if given is not None:
            changes[f.name] = tuple(given) if isinstance(given, list) else given
    try:
        return dataclasses.replace(base, **changes)
    except ValueError as e:  # the config refused a flag's value
        raise UsageError(str(e)) from e


def given_fields(base: Any, args: argparse.Namespace, prefix: str = "") -> list[str]:
    """The dotted field paths of ``base`` (a dataclass) whose ``add_dataclass_args`` flag the user
    set, e.g. ``["policy_train.lr", "eval.episodes"]`` (relative to ``prefix``)."""
    out = []
    hints = typing.get_type_hints(type(base))
    for f in dataclasses.fields(base):
        if dataclasses.is_dataclass(hints[f.name]):
            out += [f"{f.name}.{g}" for g in given_fields(getattr(base, f.name), args,
                                                          f"{prefix}{f.name}.")]
        elif getattr(args, prefix + f.name, None) is not None:
            out.append(f.name)
    return out


def get_path(cfg: Any, path: str) -> Any:
    """The value of the dotted field ``path`` of a nested dataclass (``"policy_train.lr"``)."""
    for name in path.split("."):
        cfg = getattr(cfg, name)
    return cfg


def replace_paths(cfg: T, changes: Mapping[str, Any], _prefix: str = "") -> T:
    """``cfg`` with every dotted field of ``changes`` (``{"policy_train.lr": 1e-5, ...}``) set,
    each nested dataclass rebuilt once with all its changes (so settings that must agree, e.g.
    two chunk frames, are checked together). AttributeError naming a path that does not exist."""
    own, nested = {}, {}
    for path, value in changes.items():
        head, _, rest = path.partition(".")
        if not any(f.name == head for f in dataclasses.fields(cfg)):
            raise AttributeError(f"{type(cfg).__name__} has no field {head!r} (path "
                                 f"{_prefix + path!r})")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            own[head] = value
    for head, sub in nested.items():
        own[head] = replace_paths(getattr(cfg, head), sub, f"{_prefix}{head}.")
    return dataclasses.replace(cfg, **own)
