"""The one results-folder layout every dexjax study writes, so notebooks can open any run.

    <run_dir>/
      config.json         the resolved config of the run (dataclass -> JSON), plus "study" and
                          "created" (UTC, ISO 8601)
      tables/<name>.csv   one row per item (per config and seed, per episode, per frame, ...)
      figures/<name>.png  figures made from those tables
      checkpoints/...     orbax checkpoints, when the run trains something
      summary.json        small scalars worth printing (optional); a pipeline's also holds
                          "inputs": per stage, the content hash of each input file
                          (``input_hashes``)

Tables are CSV (the standard library writes them): a header line, then rows. Every table and
column dexjax writes is named in ``dexjax.schema`` with its unit; ``ResultsDir.write_table``
refuses a column the schema does not give that table (``dexjax.schema.SchemaError``). Analysis
reads them back as pandas DataFrames (``dexjax.analysis``).

Every file is written atomically (``atomic_open``): a crash mid-write leaves the previous file
(or none), never a half-written one. A command that writes a folder holds its lock
(``folder_lock``: a second writer is refused in one line) and refuses a folder that holds
another kind of run (``check_output_folder``).
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import fcntl
import hashlib
import json
import math
import os
import secrets
from pathlib import Path
from typing import IO, Any, Iterable, Iterator, Mapping

from dexjax import schema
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
        return atomic_write_text(self.path / "config.json",
                                 json.dumps(data, indent=2, default=str) + "\n")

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
        """Write rows (dicts with the same keys, in order of first appearance) as CSV.

        Raises:
          dexjax.schema.SchemaError: ``name`` is a table of the schema and a column is not one of
            its columns (an old name included), naming it; nothing is written.
        """
        rows = list(rows)
        schema.check_written(name, dict.fromkeys(k for r in rows for k in r),
                             where=str(self.path / "tables" / f"{name}.csv"))
        return write_csv(self.table_path(name), rows)

    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        return atomic_write_text(self.path / "summary.json",
                                 json.dumps(dict(summary), indent=2, default=float) + "\n")


LOCK_FILE = ".dexjax.lock"
"""In a results folder while a process writes it: the advisory lock of ``folder_lock`` (the
file stays; the lock goes with the process that held it, however it ended)."""


class FolderBusy(OSError):
    """Another process writes the results folder (``folder_lock``)."""


@contextlib.contextmanager
def folder_lock(path: str | Path) -> Iterator[Path]:
    """Hold the write lock of results folder ``path`` (created when missing) for the block: an
    exclusive ``flock`` on ``path/.dexjax.lock``, which the kernel releases when the process
    ends (Ctrl-C, a crash or SIGKILL included), so no stale lock is ever left.

    Raises:
        FolderBusy: another process (or another lock of this one) holds it, naming the folder
            and the pid that took it.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    with open(path / LOCK_FILE, "a+") as fh:  # closing it releases the lock
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "?"
            raise FolderBusy(f"{path} is being written by another dexjax process (pid {holder}, "
                             f"lock {path / LOCK_FILE}); expected one writer: wait for it to end "
                             "or use another --out folder") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        yield path


def check_output_folder(path: str | Path, study: str) -> None:
    """Refuse to write a ``study`` run into ``path`` when it holds another run: a config.json of
    another study, or checkpoints/ (a training run's). A missing or empty folder, or one of an
    earlier ``study`` run (which the new one replaces), passes.

    Raises:
        ValueError naming the folder, what it holds and what was expected.
    """
    path = Path(path)
    config = path / "config.json"
    if config.is_file():
        try:
            held = json.loads(config.read_text()).get("study")
        except (json.JSONDecodeError, AttributeError):
            held = "<unreadable>"
        if held != study:
            raise ValueError(f"{path} holds another run (config.json of a {held!r} run); "
                             f"expected a new folder or one of an earlier {study!r} run")
    if (path / "checkpoints").exists():
        raise ValueError(f"{path} holds checkpoints/ (a training run); expected a new folder or "
                         f"one of an earlier {study!r} run")


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", newline: str | None = None) -> Iterator[IO]:
    """Write ``path`` atomically: yields a new temporary file beside it (same folder, so the
    rename stays on one file system), opened with ``mode`` "w" (text) or "wb" (bytes); on a clean
    exit it is flushed, fsynced and renamed onto ``path`` (os.replace). On an exception the
    temporary file is removed and ``path`` keeps its previous content (or stays absent). A process
    killed mid-write leaves only a hidden ``.<name>.<random>.tmp`` beside ``path``."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode is {mode!r}; expected 'w' or 'wb'")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, mode.replace("w", "x"), newline=newline) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Write ``path`` atomically through a library that opens files itself (matplotlib's
    savefig, cv2.imwrite, cv2.VideoWriter, cv2.FileStorage): yields a temporary path beside it
    that keeps its suffix (``.<stem>.<random>.tmp<suffix>``, so the format chosen by the suffix
    is the same); on a clean exit the file written there is fsynced and renamed onto ``path``
    (os.replace). On an exception the temporary file is removed and ``path`` keeps its previous
    content (or stays absent). Raises FileNotFoundError when nothing was written there."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"atomic_path: nothing was written to {tmp} for {path}")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def savefig(fig: Any, path: str | Path, **kwargs: Any) -> Path:
    """``fig.savefig(path, **kwargs)`` atomically (``atomic_path``). Returns the path."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (``atomic_open``). Returns the path."""
    with atomic_open(path) as fh:
        fh.write(text)
    return Path(path)


def sha256_file(path: str | Path, block: int = 1 << 20) -> str:
    """The sha256 hex digest of a file's bytes (read ``block`` bytes at a time)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            h.update(chunk)
    return h.hexdigest()


def _is_atomic_temp(path: Path) -> bool:
    """A temporary file ``atomic_open`` / ``atomic_path`` leaves when killed mid-write."""
    return path.name.startswith(".") and ".tmp" in path.name


def content_hash(path: str | Path) -> str:
    """The sha256 hex digest of what ``path`` holds: a file's bytes; for a folder, the lines
    ``<relative POSIX path>\0<sha256 of the file>\n`` of every file below it, sorted by path
    (temporary files of interrupted atomic writes left out), so renaming, adding or changing any
    file changes it. Raises FileNotFoundError naming the path."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    if not path.is_dir():
        raise FileNotFoundError(f"content_hash: {path} does not exist; expected a file or folder")
    files = sorted((f.relative_to(path).as_posix(), f) for f in path.rglob("*")
                   if f.is_file() and not _is_atomic_temp(f))
    h = hashlib.sha256()
    for rel, f in files:
        h.update(f"{rel}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def input_hashes(paths: Iterable[str | Path], root: str | Path) -> dict[str, str]:
    """{name: content_hash} of a stage's input files and folders; the name is the path relative
    to the results folder ``root`` when it lies inside it, else the path as given."""
    root = Path(root).absolute()
    out = {}
    for p in map(Path, paths):
        a = p.absolute()
        out[a.relative_to(root).as_posix() if a.is_relative_to(root) else str(p)] = \
            content_hash(p)
    return out


def write_csv(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> Path:
    """Write rows (dicts; columns in order of first appearance) as CSV, atomically."""
    rows = list(rows)
    fields: list[str] = []
    for r in rows:
        fields.extend(k for k in r if k not in fields)
    path = Path(path)
    with atomic_open(path, newline="") as fh:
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
