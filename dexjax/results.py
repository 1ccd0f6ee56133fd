"""The one results-folder layout every dexjax study writes, so notebooks can open any run.

    <run_dir>/
      config.json         the resolved config of the run (dataclass -> JSON), plus "study" and
                          "created" (UTC, ISO 8601)
      tables/<name>.csv   one row per item (per config and seed, per episode, per frame, ...)
      figures/<name>.png  figures made from those tables
      checkpoints/...     orbax checkpoints, when the run trains something
      summary.json        small scalars worth printing (optional)

Tables are CSV (the standard library writes them; no pandas needed): a header line, then rows.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping

from dexjax.configs import to_dict


class ResultsDir:
    """A run's results folder (created on first use)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    def write_config(self, cfg: Any, study: str, **extra: Any) -> Path:
        """config.json: ``study``, the time, ``cfg`` (a dataclass or mapping) and ``extra``."""
        data = to_dict(cfg) if not isinstance(cfg, Mapping) else dict(cfg)
        data = {"study": study, "created": _dt.datetime.now(_dt.timezone.utc).isoformat(), **data,
                **extra}
        out = self.path / "config.json"
        out.write_text(json.dumps(data, indent=2, default=str) + "\n")
        return out

    def table_path(self, name: str) -> Path:
        (self.path / "tables").mkdir(exist_ok=True)
        return self.path / "tables" / f"{name}.csv"

    def figure_path(self, name: str) -> Path:
        (self.path / "figures").mkdir(exist_ok=True)
        return self.path / "figures" / f"{name}.png"

    @property
    def checkpoint_dir(self) -> Path:
        return (self.path / "checkpoints").absolute()

    def write_table(self, name: str, rows: Iterable[Mapping[str, Any]]) -> Path:
        """Write rows (dicts with the same keys, in order of first appearance) as CSV."""
        return write_csv(self.table_path(name), rows)

    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        out = self.path / "summary.json"
        out.write_text(json.dumps(dict(summary), indent=2, default=float) + "\n")
        return out


def write_csv(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> Path:
    rows = list(rows)
    fields: list[str] = []
    for r in rows:
        fields.extend(k for k in r if k not in fields)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: _plain(v) for k, v in r.items()})
    return path


def read_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a CSV written by ``write_csv``, numbers parsed back to int/float, 'True'/'False' to bool."""
    with open(path, newline="") as fh:
        return [{k: _parse(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def _plain(v: Any) -> Any:
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:
        v = v.item()
    if isinstance(v, (list, tuple)):
        return json.dumps(list(v))
    return v


def _parse(s: str) -> Any:
    if s in ("True", "False"):
        return s == "True"
    for conv in (int, float):
        try:
            value = conv(s)
            return value if conv is int or not math.isnan(value) or s.lower() == "nan" else value
        except ValueError:
            continue
    return s
