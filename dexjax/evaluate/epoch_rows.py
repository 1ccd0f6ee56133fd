"""The episode rows of a training run's evaluations, kept between runs: a .jsonl file per run,
written atomically and read back, so a resumed run keeps the epochs it evaluated."""

from __future__ import annotations

import json
from pathlib import Path

from dexjax import schema as S
from dexjax.evaluate.metrics import aggregate
from dexjax.results import atomic_write_text


def write_rows(path: Path, rows: list[dict]) -> None:
    """Episode rows as JSON lines, written atomically (dexjax.results.atomic_write_text)."""
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def read_rows(path: Path) -> list[dict]:
    """The rows ``write_rows`` wrote ([] when the file does not exist)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class EpochRows:
    """The episode rows of one training run's evaluations (each with an ``epoch`` and a ``config``
    column), in memory and, with ``path`` (a .jsonl file), on disk: read back on construction and
    written atomically by ``save``, so a resumed run keeps the evaluations of earlier epochs."""

    def __init__(self, path: Path | None = None):
        self.path = None if path is None else Path(path)
        self.rows: list[dict] = read_rows(self.path) if self.path else []

    def evaluated_epochs(self, conditions) -> set[int]:
        """Epochs whose rows are complete for every condition name in ``conditions``."""
        done = [{r[S.EPOCH] for r in self.rows if r[S.CONFIG] == name} for name in conditions]
        return set.intersection(*done) if done else set()

    def record(self, epoch: int, name: str, rows: list[dict]) -> dict:
        """Keep ``rows`` (condition ``name`` at ``epoch``) in place of any earlier ones; returns
        {"<name>/<column>"} for the columns of dexjax.schema.POLICY_EVALS_TABLE.per_condition."""
        self.rows = [r for r in self.rows
                     if not (r[S.CONFIG] == name and r[S.EPOCH] == epoch)] + rows
        return self.summary(epoch, name)

    def summary(self, epoch: int, name: str) -> dict:
        """{"<name>/<column>"} of the rows kept for condition ``name`` at ``epoch``."""
        agg = aggregate([r for r in self.rows if r[S.CONFIG] == name and r[S.EPOCH] == epoch],
                        resamples=1000)[0]
        return {S.condition_column(name, col): agg[col]
                for col in S.POLICY_EVALS_TABLE.per_condition}

    def save(self) -> None:
        if self.path is not None:
            write_rows(self.path, self.rows)
