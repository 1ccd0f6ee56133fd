"""dexjax.configs: JSON round trips of nested frozen configs, and CLI flags from their fields."""

import argparse
import dataclasses

import pytest

from dexjax.configs import (
    UsageError,
    add_dataclass_args,
    attribute_docs,
    dataclass_from_args,
    from_dict,
    to_dict,
)


@dataclasses.dataclass(frozen=True)
class Inner:
    size: int = 3
    ranges: tuple[float, float] = (0.1, 0.2)
    goal: tuple[float, float, float] | None = None
    cap: int | None = None


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    flag: bool = False
    inner: Inner = Inner()
    levels: tuple[float, ...] = (0.0, 1.0)


def test_round_trip_rebuilds_nested_dataclasses_and_tuples():
    cfg = Outer(name="y", flag=True, inner=Inner(size=5, goal=(1.0, 2.0, 3.0)), levels=(0.5,))
    back = from_dict(Outer, to_dict(cfg))
    assert back == cfg
    assert isinstance(back.inner.goal, tuple) and isinstance(back.levels, tuple)


def test_unknown_key_is_an_error_not_ignored():
    with pytest.raises(ValueError, match="unknown config keys.*'sise'"):
        from_dict(Inner, {"sise": 4})


def test_cli_flags_override_only_what_is_given():
    p = argparse.ArgumentParser()
    add_dataclass_args(p, Outer)
    args = p.parse_args(["--inner.size", "7", "--levels", "0", "2", "--flag", "true"])
    cfg = dataclass_from_args(Outer(name="kept"), args)
    assert cfg == Outer(name="kept", flag=True, inner=Inner(size=7), levels=(0.0, 2.0))
    with pytest.raises(SystemExit):
        p.parse_args(["--flag", "maybe"])


def test_an_optional_scalar_gets_a_flag_of_its_type():
    p = argparse.ArgumentParser()
    add_dataclass_args(p, Outer)
    assert dataclass_from_args(Outer(), p.parse_args([])).inner.cap is None
    cfg = dataclass_from_args(Outer(), p.parse_args(["--inner.cap", "4"]))
    assert cfg.inner.cap == 4 and isinstance(cfg.inner.cap, int)
    with pytest.raises(SystemExit):
        p.parse_args(["--inner.cap", "four"])


@dataclasses.dataclass(frozen=True)
class Documented:
    """Settings with every form of docstring entry.

    Attributes:
        rate: a share of 50%
            (a continuation line).
        low, high: the range's ends.
        mode: how; count: how many.
        unknown: an entry of no field (ignored).

    Note:
        not an entry: of anything.
    """

    rate: float = 0.5
    low: int = 1
    high: int = 2
    mode: str = "a"
    count: int = 3
    bare: tuple[float, ...] = ()


@dataclasses.dataclass(frozen=True)
class Bare:
    """Attributes:
    size: entries at the indent of the header line (the docstring's first line).
    """

    size: int = 1


def test_attribute_docs_reads_the_entries_of_the_fields():
    assert attribute_docs(Documented) == {"rate": "a share of 50% (a continuation line).",
                                          "low": "the range's ends.", "high": "the range's ends.",
                                          "mode": "how", "count": "how many."}
    assert attribute_docs(Bare) == {"size": "entries at the indent of the header line (the "
                                            "docstring's first line)."}
    assert attribute_docs(Inner) == {}  # no docstring of its own


def flag_help(parser, flag):
    return next(a.help for a in parser._actions if flag in a.option_strings)


def test_flags_show_their_help_default_and_choices():
    p = argparse.ArgumentParser()
    add_dataclass_args(p, Documented, base=Documented(high=7),
                       choices={(Documented, "mode"): ("a", "b")})
    assert flag_help(p, "--rate") == "a share of 50%% (a continuation line). (default: 0.5)"
    assert flag_help(p, "--high") == "the range's ends. (default: 7)"  # base's value
    assert flag_help(p, "--bare") == "(default: ())"
    text = " ".join(p.format_help().split())
    assert "--rate RATE a share of 50% (a continuation line). (default: 0.5)" in text
    assert "--mode {a,b} how (default: a)" in text
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "c"])
    p = argparse.ArgumentParser()
    add_dataclass_args(p, Outer)
    assert flag_help(p, "--flag") == "(default: false)"
    assert flag_help(p, "--inner.ranges") == "(default: 0.1 0.2)"
    assert flag_help(p, "--name") == "(default: x)"


@dataclasses.dataclass(frozen=True)
class Checked:
    size: int = 1

    def __post_init__(self):
        if self.size < 1:
            raise ValueError(f"Checked.size is {self.size}; expected >= 1")


def test_a_refused_flag_value_is_a_usage_error():
    p = argparse.ArgumentParser()
    add_dataclass_args(p, Checked)
    with pytest.raises(UsageError, match="Checked.size is 0; expected >= 1"):
        dataclass_from_args(Checked(), p.parse_args(["--size", "0"]))
