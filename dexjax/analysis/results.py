"""Open results folders (one run or a tree of runs) and read their tables joined with configs.

A run is a folder written through ``dexjax.results.ResultsDir``: ``config.json``,
``tables/<name>.csv``, ``figures/<name>.png``, ``checkpoints/``, ``summary.json``. A study such as
``dexjax quickstart`` writes one folder with one sub-run per stage; experiments write folders of
the same kind. ``load_results`` finds every run below the given folders, and ``Results.table``
concatenates one table over all runs that have it, each row joined with its run's flattened config
(``{"vae": {"latent_dim": 20}}`` -> column ``vae.latent_dim``) and the run's name (column ``run``).
A sub-run inherits the config keys of the runs above it; its own keys win; table columns win over
config keys.

Tables are pandas DataFrames whose columns are those of ``dexjax.schema`` (a table written with
an old column name is read with it renamed, an unknown column raises ``SchemaError``).
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from dexjax import schema

_NOT_RUN_DIRS = frozenset({"tables", "figures", "checkpoints"})
_MISSING = ["", "nan", "NaN"]
"""The cells read as missing (NaN): what dexjax.results.write_csv writes for None and NaN."""
_EXACT_FLOATS = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
"""read_csv's floats exactly as written (repr): pandas 3 parses them so by default (and deprecates
the argument); pandas 2's default parser may differ in the last bit."""


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> one level with dotted keys; lists become tuples (hashable, groupable).

    Args:
      config: a config as read from ``config.json``.
      prefix: prepended to every key (used by the recursion).

    Returns:
      ``{"vae.latent_dim": 20, "seeds": (0, 1), ...}``.
    """
    flat: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_config(value, prefix=f"{name}."))
        elif isinstance(value, list):
            flat[name] = _to_tuple(value)
        else:
            flat[name] = value
    return flat


def _to_tuple(value: Any) -> Any:
    return tuple(_to_tuple(v) for v in value) if isinstance(value, list) else value


def where(table: pd.DataFrame) -> str:
    """``table '<name>' (<files>)`` for messages: the name and files ``read_table`` recorded."""
    name, sources = table.attrs.get("name", "table"), table.attrs.get("sources", ())
    if not sources:
        return f"table {name!r}"
    more = f" (+{len(sources) - 3} more)" if len(sources) > 3 else ""
    return f"table {name!r} ({', '.join(str(s) for s in sources[:3])}{more})"


def require(table: pd.DataFrame, *columns: str) -> None:
    """KeyError naming the missing columns, the table and its files, if any is absent."""
    schema.require(list(table.columns), *columns, where=where(table))


def read_table(path: str | os.PathLike, name: str | None = None) -> pd.DataFrame:
    """One CSV table as a DataFrame, its columns under the schema's names.

    Cells: ``True``/``False`` are bools, numbers numbers, an empty cell or ``nan`` is NaN (a
    column with one becomes float, or object beside bools and strings); anything else a string.

    Args:
      path: ``tables/<name>.csv``.
      name: the table's kind (default the file stem), for ``dexjax.schema.check_columns``: a
        column under an old name is renamed (``dexjax.schema.RENAMES``); an unknown one raises.

    Returns:
      The DataFrame, with ``attrs["name"]`` and ``attrs["sources"]`` (for messages).

    Raises:
      dexjax.schema.SchemaError: a column the schema does not give this table, naming it.
    """
    path = Path(path)
    name = path.stem if name is None else name
    try:
        table = pd.read_csv(path, keep_default_na=False, na_values=_MISSING, **_EXACT_FLOATS)
    except pd.errors.EmptyDataError:  # no rows and no header: a table written from no rows
        table = pd.DataFrame()
    renames = schema.check_columns(name, table.columns, where=str(path))
    table = table.rename(columns=renames)
    table.attrs.update(name=name, sources=(path,))
    return table


@dataclass(frozen=True)
class Run:
    """One results folder.

    Attributes:
      path: the folder.
      name: its path relative to the folder given to ``load_results`` (``"."`` for that folder
        itself), posix style, e.g. ``"eval"`` or ``"sweep"``.
      config: its own ``config.json`` (``{}`` when it has none).
      flat_config: the flattened configs of the runs above it and its own, its own keys winning.
    """

    path: Path
    name: str
    config: dict = field(repr=False)
    flat_config: dict = field(repr=False)

    @property
    def table_names(self) -> list[str]:
        """Names of the tables in ``tables/`` (file stems), sorted."""
        tdir = self.path / "tables"
        return sorted(p.stem for p in tdir.glob("*.csv")) if tdir.is_dir() else []

    def has_table(self, name: str) -> bool:
        return (self.path / "tables" / f"{name}.csv").is_file()

    def table(self, name: str) -> pd.DataFrame:
        """``tables/<name>.csv`` as written (no config joined; ``read_table``).

        Raises:
          FileNotFoundError: naming the file and the tables this run does have.
        """
        path = self.path / "tables" / f"{name}.csv"
        if not path.is_file():
            raise FileNotFoundError(f"run {self.name!r} ({self.path}) has no table {name!r} "
                                    f"(expected {path}); its tables: {self.table_names}")
        return read_table(path, name)

    @property
    def figures(self) -> dict[str, Path]:
        """``figures/<name>.png`` by name."""
        fdir = self.path / "figures"
        return {p.stem: p for p in sorted(fdir.glob("*.png"))} if fdir.is_dir() else {}

    @property
    def summary(self) -> dict:
        """``summary.json`` (``{}`` when absent)."""
        p = self.path / "summary.json"
        return json.loads(p.read_text()) if p.is_file() else {}

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"


class Results:
    """All runs found below one or more folders."""

    def __init__(self, roots: Sequence[Path], runs: Sequence[Run]):
        self.roots = tuple(roots)
        self.runs = list(runs)

    def __repr__(self) -> str:
        return f"Results({[str(r) for r in self.roots]}, runs={[r.name for r in self.runs]})"

    def __len__(self) -> int:
        return len(self.runs)

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.runs]

    def run(self, name: str) -> Run:
        """The run called ``name``, or the only run whose name ends in ``/name``.

        Raises:
          KeyError: no such run (or several match); the message lists the runs.
        """
        exact = [r for r in self.runs if r.name == name]
        if exact:
            return exact[0]
        suffix = [r for r in self.runs if r.name.endswith("/" + name)]
        if len(suffix) == 1:
            return suffix[0]
        what = "several runs match" if suffix else "no run"
        raise KeyError(f"{what} {name!r} under {[str(r) for r in self.roots]}; runs: {self.names}")

    def has_run(self, name: str) -> bool:
        try:
            self.run(name)
        except KeyError:
            return False
        return True

    @property
    def table_names(self) -> dict[str, list[str]]:
        """Table name -> names of the runs that have it."""
        out: dict[str, list[str]] = {}
        for r in self.runs:
            for t in r.table_names:
                out.setdefault(t, []).append(r.name)
        return out

    def runs_with(self, table: str, columns: Sequence[str] = (), nested: str = "outer"
                  ) -> list[Run]:
        """Runs that have ``tables/<table>.csv`` with all of ``columns`` in its header.

        Args:
          nested: ``"outer"`` skips a run below another run that has the same table (a stage
            such as eval/ writes the concatenation of its sub-runs' tables, which would otherwise
            count every row twice); ``"all"`` keeps every run.
        """
        if nested not in ("outer", "all"):
            raise ValueError(f"nested={nested!r}: expected 'outer' or 'all'")
        found = []
        for r in self.runs:
            if r.has_table(table) and set(columns) <= set(_header(r.path / "tables" /
                                                                 f"{table}.csv", table)):
                found.append(r)
        if nested == "outer":
            paths = [r.path.resolve() for r in found]
            found = [r for r in found
                     if not any(p != r.path.resolve() and p in r.path.resolve().parents
                                for p in paths)]
        return found

    def table(self, name: str, runs: Sequence[str | Run] | None = None, columns: Sequence[str] = (),
              join_config: bool = True, nested: str = "outer") -> pd.DataFrame:
        """One table over every run that has it (or over ``runs``), rows joined with configs:
        the runs' tables (``read_table``) one after the other, then ``run`` and each config key
        the table lacks as constant columns; a column a run's table lacks is NaN in its rows.

        Args:
          name: the table, e.g. ``"episodes"`` for ``tables/episodes.csv``.
          runs: restrict to these runs (names or Run objects); default all runs with the table.
          columns: only runs whose table has all of these columns (e.g. ``("epoch",)``).
          join_config: add each run's flattened config keys and a ``run`` column.
          nested: see ``runs_with`` (default: outermost runs only, no row counted twice).

        Raises:
          FileNotFoundError: no run has the table; the message lists the tables there are.
        """
        if runs is None:
            chosen = self.runs_with(name, columns, nested=nested)
        else:
            chosen = [self.run(r) if isinstance(r, str) else r for r in runs]
            missing = [r.name for r in chosen if not r.has_table(name)]
            if missing:
                raise FileNotFoundError(f"runs {missing} have no table {name!r}; "
                                        f"tables there are: {self.table_names}")
        if not chosen:
            need = f" with columns {list(columns)}" if columns else ""
            raise FileNotFoundError(
                f"no run under {[str(r) for r in self.roots]} has a table {name!r}{need} "
                f"(tables/{name}.csv); tables there are: {self.table_names}")
        frames = [_joined(r, r.table(name)) if join_config else r.table(name) for r in chosen]
        table = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
        table.attrs.update(name=name, sources=tuple(p for f in frames
                                                    for p in f.attrs["sources"]))
        return table


def _joined(run: Run, table: pd.DataFrame) -> pd.DataFrame:
    """``table`` with ``run`` (the run's name, unless the table has that column) and each of the
    run's flattened config keys the table lacks, as constant columns (table columns win)."""
    add = {} if schema.RUN in table.columns else {schema.RUN: run.name}
    add.update({k: v for k, v in run.flat_config.items()
                if k not in table.columns and k not in add})
    const = pd.DataFrame({k: [v] * len(table) for k, v in add.items()}, index=table.index)
    out = pd.concat([table, const], axis=1)
    out.attrs.update(table.attrs)
    return out


def _header(path: Path, name: str) -> list[str]:
    """A table's columns from its first line, under the schema's names (``read_table``)."""
    with open(path, newline="") as fh:
        first = fh.readline().strip()
    header = next(csv.reader([first])) if first else []
    renames = schema.check_columns(name, header, where=str(path))
    return [renames.get(c, c) for c in header]


def _is_run_dir(path: Path) -> bool:
    """A run has config.json, tables/ or summary.json; a stage folder with only its own JSON
    metadata (prior/prior.json, demos/index.json) counts too, so it can be found by name."""
    return ((path / "config.json").is_file() or (path / "tables").is_dir()
            or (path / "summary.json").is_file() or any(path.glob("*.json")))


def _find_runs(root: Path, base: Path, inherited: dict, prefix: str) -> list[Run]:
    runs = []
    flat = dict(inherited)
    if _is_run_dir(root):
        cfg_path = root / "config.json"
        try:
            config = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"{cfg_path} is not valid JSON: {e}") from None
        if not isinstance(config, dict):
            raise ValueError(f"{cfg_path} holds a {type(config).__name__}, expected an object")
        flat.update(flatten_config(config))
        rel = root.relative_to(base).as_posix()
        name = rel if not prefix else (prefix if rel == "." else f"{prefix}/{rel}")
        runs.append(Run(path=root, name=name, config=config, flat_config=flat))
    for child in sorted(p for p in root.iterdir() if p.is_dir()):
        if child.name in _NOT_RUN_DIRS or child.name.startswith("."):
            continue
        runs.extend(_find_runs(child, base, flat, prefix))
    return runs


def results_folder(env: str = "DEXJAX_RESULTS", default: str = "results/quickstart") -> list[Path]:
    """The results folder(s) a notebook should open: ``$DEXJAX_RESULTS`` (``os.pathsep``
    separates several), else ``default``.

    A relative path is taken from the current folder, or else from the nearest folder above it
    that holds ``pyproject.toml`` (the repository root: Jupyter runs a notebook in notebooks/).

    Raises:
      FileNotFoundError: a folder is in neither place; the message says how to make it.
    """
    given = os.environ.get(env) or default
    found = []
    for p in (Path(s).expanduser() for s in given.split(os.pathsep) if s):
        candidates = [p] if p.is_absolute() else [Path.cwd() / p] + [
            d / p for d in Path.cwd().parents if (d / "pyproject.toml").is_file()][:1]
        hit = next((c for c in candidates if c.is_dir()), None)
        if hit is None:
            raise FileNotFoundError(
                f"results folder {p} not found (looked in {[str(c) for c in candidates]}); make "
                f"it with `dexjax quickstart --out {p}` or point ${env} at a results folder")
        found.append(hit.resolve())
    return found


def load_results(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> Results:
    """Every run below one folder or several (``os.pathsep``-separated in one string works too).

    Args:
      paths: a results folder, or a list of them. With several, run names are prefixed by each
        folder's name (``"quickstart/eval"``, ``"noise_robustness"``).

    Returns:
      ``Results`` with one ``Run`` per folder holding ``config.json``, ``tables/`` or
      ``summary.json``, found recursively (``tables/``, ``figures/``, ``checkpoints/`` and hidden
      folders are not searched).

    Raises:
      FileNotFoundError: a folder does not exist, or holds no run at all.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [p for p in str(paths).split(os.pathsep) if p]
    roots = [Path(p).expanduser() for p in paths]
    if not roots:
        raise ValueError("load_results: expected at least one results folder, got none")
    runs: list[Run] = []
    for root in roots:
        if not root.is_dir():
            raise FileNotFoundError(f"results folder {root} does not exist (make one with "
                                    "`dexjax quickstart --out <folder>`)")
        prefix = root.resolve().name if len(roots) > 1 else ""
        found = _find_runs(root, root, {}, prefix)
        if not found:
            raise FileNotFoundError(f"{root} holds no results run (no config.json, tables/ or "
                                    "summary.json in it or below it)")
        runs.extend(found)
    return Results(roots, runs)
