"""Glove recording files: the in-memory GloveRecording and its ``.jsonl`` file, written and read.

Shape letters: S glove samples, K = 21 keypoints (MANO order, dexjax.spaces.KEYPOINTS).

Recording file (``.jsonl``): a header line ``{"format": "dexjax-glove", "version": 1, ...}``,
then one line per sample ``{"t": seconds, "kp": [[x, y, z] * 21], "hand_pos": [3],
"hand_quat": [w, x, y, z]}``; lines are appended as they arrive, so a crash loses at most one line.
On load a malformed line (a truncated last line, a wrong shape, a non-finite value), a sample
whose time is implausibly far from its neighbours' (``time_outliers``) and one out of time order
are skipped, counted per reason and reported in one warning with their line numbers; the rest is
kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from dexjax.acquisition.glove_packet import MAX_TIME_JUMP_S, GloveSample, PacketError, parse_json
from dexjax.results import atomic_path

FORMAT = "dexjax-glove"


@dataclasses.dataclass
class GloveRecording:
    """A recorded glove stream.

    Attributes:
        times: [S] seconds, strictly increasing.
        keypoints: [S, 21, 3] metres, glove hand frame.
        hand_pos: [S, 3] metres; hand_quat: [S, 4] (w, x, y, z), studio frame.
        meta: header fields (side, port, stats, ...).
    """

    times: np.ndarray
    keypoints: np.ndarray
    hand_pos: np.ndarray
    hand_quat: np.ndarray
    meta: dict

    @classmethod
    def from_samples(cls, samples: Iterable[GloveSample], meta: dict | None = None):
        samples = list(samples)
        if not samples:
            raise ValueError("no glove samples")
        return cls(np.array([s.t for s in samples]), np.stack([s.keypoints for s in samples]),
                   np.stack([s.hand_pos for s in samples]),
                   np.stack([s.hand_quat for s in samples]), dict(meta or {}))

    def samples(self) -> Iterator[GloveSample]:
        for i in range(self.times.shape[0]):
            yield GloveSample(float(self.times[i]), self.keypoints[i], self.hand_pos[i],
                              self.hand_quat[i])


class RecordingWriter:
    """Appends samples to a .jsonl recording, one flushed line each."""

    def __init__(self, path: str | Path, meta: dict | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w")
        header = {"format": FORMAT, "version": 1, "keypoint_order": "MANO", "units": "m",
                  "frame": "glove hand", **(meta or {})}
        self._fh.write(json.dumps(header) + "\n")

    def write(self, s: GloveSample) -> None:
        line = {"t": s.t, "kp": np.round(s.keypoints, 7).tolist(),
                "hand_pos": np.round(s.hand_pos, 7).tolist(),
                "hand_quat": np.round(s.hand_quat, 9).tolist()}
        self._fh.write(json.dumps(line) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def save_recording(path: str | Path, rec: GloveRecording) -> Path:
    """Write a whole GloveRecording as .jsonl, atomically (dexjax.results.atomic_path)."""
    with atomic_path(path) as tmp, RecordingWriter(tmp, rec.meta) as w:
        for s in rec.samples():
            w.write(s)
    return Path(path)


_LINE_ARRAYS = {"kp": (21, 3), "hand_pos": (3,), "hand_quat": (4,)}


def sample_from_line(line: bytes) -> GloveSample:
    """One sample line of a recording -> GloveSample. Raises ValueError (PacketError for text
    that is not bounded JSON) naming the field that is missing, mis-shaped or not finite."""
    d = parse_json(line)
    if not isinstance(d, dict):
        raise ValueError(f"a JSON {type(d).__name__}; expected an object")
    missing = [k for k in ("t", *_LINE_ARRAYS) if k not in d]
    if missing:
        raise ValueError(f"missing field(s) {', '.join(missing)}")
    t = d["t"]
    if not isinstance(t, float) or not math.isfinite(t):
        raise ValueError(f"t is {t!r}; expected a finite number of seconds")
    arrays = {}
    for key, shape in _LINE_ARRAYS.items():
        try:
            a = np.asarray(d[key], float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{key} is not an array of numbers ({e})") from e
        if a.shape != shape:
            raise ValueError(f"{key} has shape {list(a.shape)}; expected {list(shape)}")
        if not np.isfinite(a).all():
            raise ValueError(f"{key} has non-finite values")
        arrays[key] = a
    return GloveSample(t, arrays["kp"], arrays["hand_pos"], arrays["hand_quat"])


def time_outliers(t: np.ndarray, max_jump_s: float = MAX_TIME_JUMP_S,
                  half_window: int = 5) -> np.ndarray:
    """[S] bool: samples whose time is more than ``max_jump_s`` from the median time of the
    ``2 * half_window + 1`` samples around them (a window shifted inside at the ends).

    Times in file order, seconds. A sorted stream is never flagged inside (the median of a
    centred window of sorted times is the sample's own), however long its gaps; a corrupt time
    (up to ``half_window`` in a row) is flagged without moving its neighbours' medians by more
    than ``half_window`` samples. Only a gap over ~``max_jump_s`` within ``half_window`` samples
    of either end can flag genuine samples there.
    """
    n = t.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    w = min(2 * half_window + 1, n if n % 2 else n - 1)  # odd: a median that is a sample
    start = np.clip(np.arange(n) - w // 2, 0, n - w)
    med = np.median(t[start[:, None] + np.arange(w)], axis=1)
    return np.abs(t - med) > max_jump_s


def increasing(t: np.ndarray) -> np.ndarray:
    """[S] bool: samples later than every sample before them (the others are out of order or
    repeated). Times in seconds."""
    before = np.maximum.accumulate(np.concatenate([[-np.inf], t]))[:-1]
    return t > before


def _skip_report(path: Path, n_lines: int, counts: dict[str, int],
                 reasons: dict[int, tuple[str, str]], shown: int = 10) -> str:
    """The warning for skipped lines: counts per reason and the first ``shown`` lines."""
    head = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
    lines = "; ".join(f"line {i}: {why}" for i, (_, why) in sorted(reasons.items())[:shown])
    more = f"; and {len(reasons) - shown} more" if len(reasons) > shown else ""
    return (f"glove recording {path}: skipped {len(reasons)} of {n_lines} sample lines ({head}): "
            f"{lines}{more}")


def load_recording(path: str | Path, max_jump_s: float = MAX_TIME_JUMP_S) -> GloveRecording:
    """Read a .jsonl recording, keeping every good sample.

    Skipped, each counted and listed (with its line number) in one RuntimeWarning: a
    ``malformed`` line (not JSON, e.g. a truncated last line; a missing, mis-shaped or
    non-finite field), a ``time_jump`` (its time more than ``max_jump_s`` seconds from its
    neighbours', ``time_outliers``), an ``out_of_order`` one (not later than an earlier sample).
    Blank lines are ignored. ``meta['skipped']`` holds the counts per reason and
    ``meta['skipped_lines']`` their sum.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"glove recording {path} does not exist")
    lines = path.read_bytes().splitlines()
    try:
        header = parse_json(lines[0], parse_int=int) if lines else {}
    except PacketError:
        header = {}
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{path}: first line is not a '{FORMAT}' header; not a glove recording")
    samples, numbers, reasons = [], [], {}  # reasons: line number -> (reason, message)
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            samples.append(sample_from_line(line))
            numbers.append(number)
        except ValueError as e:
            reasons[number] = ("malformed", str(e))
    t = np.array([s.t for s in samples])
    jump = time_outliers(t, max_jump_s)
    for i in np.flatnonzero(jump):
        reasons[numbers[i]] = ("time_jump", f"t = {t[i]:.6g} s is more than {max_jump_s:g} s "
                                            "from the median time of its neighbours")
    order = np.zeros(t.shape, bool)
    order[~jump] = increasing(t[~jump])
    for i in np.flatnonzero(~jump & ~order):
        reasons[numbers[i]] = ("out_of_order", f"t = {t[i]:.6g} s is not after the samples "
                                               "before it")
    kept = [s for s, ok in zip(samples, order) if ok]
    counts = {r: sum(1 for reason, _ in reasons.values() if reason == r)
              for r in ("malformed", "time_jump", "out_of_order")}
    report = _skip_report(path, len(lines) - 1, counts, reasons) if reasons else ""
    if not kept:
        raise ValueError(f"{path}: no valid samples. {report}")
    if reasons:
        warnings.warn(report, RuntimeWarning, stacklevel=2)
    return GloveRecording.from_samples(kept, {**header, "skipped": counts,
                                              "skipped_lines": len(reasons)})
