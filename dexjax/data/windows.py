"""The cached prior dataset and its windows of N frames, never materialised.

On disk (CONTRACTS.md): ``<dir>/prior.npz`` holds frames [F, 25] float32 (all sequences
concatenated), seq_offsets [S + 1] int64 (sequence s is frames[seq_offsets[s]:seq_offsets[s+1]]),
split [S] int8 (0 train, 1 val), mean [25], std [25]; ``<dir>/prior.json`` holds the build report
(sources, fps = 30, counts of sequences and frames, sequences shorter than N, NaN frames).

A window is named by its start frame: ``window_starts`` lists the starts of windows that lie inside
one sequence, ``gather_windows`` slices a batch of them out of the concatenated frames. The split is
by sequence, so no train window shares a frame with a val window.

Shape letters: F frames, S sequences, W windows, B batch, N window length, A = 25.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from dexjax.results import atomic_open, atomic_write_text
from dexjax.spaces import ACTION_DIM, chunk_in_frame, perturb_wrist

STD_FLOOR = 1e-2
TRAIN, VAL = 0, 1


@dataclasses.dataclass(frozen=True)
class PriorDataset:
    """The prior: concatenated 25-D frames at 30 fps with sequence boundaries and a split.

    Attributes:
        frames: [F, 25] float32.
        seq_offsets: [S + 1] int64, increasing, seq_offsets[0] = 0, seq_offsets[-1] = F.
        split: [S] int8, 0 train, 1 val.
        mean: [25] float32, per-dimension mean of the train frames.
        std: [25] float32, per-dimension std of the train frames, clipped at 1e-2.
        info: the build report (prior.json).
    """

    frames: np.ndarray
    seq_offsets: np.ndarray
    split: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        check_prior_arrays(self.frames, self.seq_offsets, self.split, self.mean, self.std)

    @property
    def num_sequences(self) -> int:
        return int(len(self.seq_offsets) - 1)

    def sequence_ids(self, which: str) -> np.ndarray:
        """Indices of the "train", "val" or "all" sequences: [S'] int64."""
        if which == "all":
            return np.arange(self.num_sequences)
        if which not in ("train", "val"):
            raise ValueError(f"which is {which!r}; expected 'train', 'val' or 'all'")
        return np.flatnonzero(self.split == (TRAIN if which == "train" else VAL))

    def starts(self, n: int, stride: int = 1, which: str = "train") -> np.ndarray:
        """Window starts [W] int32 of the chosen split (see ``window_starts``)."""
        return window_starts(self.seq_offsets, self.sequence_ids(which), n, stride)


def check_prior_arrays(frames, seq_offsets, split, mean, std, where: str = "PriorDataset") -> None:
    """Raise ValueError (naming ``where`` and the field) unless the arrays form a valid prior."""
    frames, seq_offsets, split = np.asarray(frames), np.asarray(seq_offsets), np.asarray(split)
    if frames.ndim != 2 or frames.shape[1] != ACTION_DIM:
        raise ValueError(f"{where}: frames has shape {frames.shape}; expected [F, {ACTION_DIM}]")
    if seq_offsets.ndim != 1 or len(seq_offsets) < 1 or seq_offsets[0] != 0 \
            or seq_offsets[-1] != len(frames) or np.any(np.diff(seq_offsets) < 0):
        raise ValueError(f"{where}: seq_offsets must increase from 0 to F = {len(frames)}; "
                         f"got {seq_offsets[:5]}...{seq_offsets[-3:]}")
    if split.shape != (len(seq_offsets) - 1,) or not np.all(np.isin(split, (TRAIN, VAL))):
        raise ValueError(f"{where}: split has shape {split.shape} / values {np.unique(split)}; "
                         f"expected [{len(seq_offsets) - 1}] of 0 (train) / 1 (val)")
    for name, v in (("mean", mean), ("std", std)):
        if np.asarray(v).shape != (ACTION_DIM,):
            raise ValueError(f"{where}: {name} has shape {np.asarray(v).shape}; expected [25]")
        bad = np.flatnonzero(~np.isfinite(np.asarray(v, float)))
        if len(bad):
            raise ValueError(f"{where}: {name} is {np.asarray(v)[bad[0]]} at dimension {bad[0]} "
                             f"({len(bad)} of 25 non-finite); expected finite statistics "
                             "(rebuild the prior)")
    if np.any(np.asarray(std) <= 0):
        raise ValueError(f"{where}: std has entries <= 0; expected positive (clipped at 1e-2)")


def check_finite_frames(frames: np.ndarray) -> None:
    """Raise ValueError naming the count and the first index of the frames [F, 25] that hold a
    NaN or infinite value (a prior's build drops such frames, so a prior has none)."""
    bad = np.flatnonzero(~np.isfinite(np.asarray(frames)).all(axis=1))
    if len(bad):
        raise ValueError(f"prior: {len(bad)} of {len(frames)} frames have NaN or infinite values "
                         f"(first: frame {bad[0]}); expected finite frames (rebuild the prior)")


def save_prior(out_dir: str | Path, frames: np.ndarray, seq_offsets: np.ndarray,
               split: np.ndarray, mean: np.ndarray, std: np.ndarray,
               info: dict[str, Any]) -> Path:
    """Write prior.json + prior.npz into out_dir, each atomically, any old prior.npz removed
    first and the new one written last: a folder holds a prior.npz only when both files are
    complete and of one build (a stage that skips on prior.npz existing never sees a partial
    one). Returns out_dir."""
    check_prior_arrays(frames, seq_offsets, split, mean, std, where=str(out_dir))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "prior.npz").unlink(missing_ok=True)
    atomic_write_text(out / "prior.json", json.dumps(info, indent=2, default=_json_default) + "\n")
    with atomic_open(out / "prior.npz", "wb") as fh:
        np.savez(fh, frames=np.asarray(frames, np.float32),
                 seq_offsets=np.asarray(seq_offsets, np.int64), split=np.asarray(split, np.int8),
                 mean=np.asarray(mean, np.float32), std=np.asarray(std, np.float32))
    return out


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def load_prior(path: str | Path) -> PriorDataset:
    """Read a prior folder (or its prior.npz). Errors name the file and what is wrong."""
    path = Path(path)
    d = path.parent if path.suffix == ".npz" else path
    npz = d / "prior.npz"
    if not npz.exists():
        raise FileNotFoundError(
            f"{npz}: no prior here; build one with `dexjax prior build --out {d}`")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("frames", "seq_offsets", "split", "mean", "std")}
    except KeyError as e:
        raise ValueError(f"{npz}: missing array {e}; expected frames, seq_offsets, split, mean, "
                         "std") from e
    except Exception as e:
        raise ValueError(f"{npz}: not a readable prior ({type(e).__name__}: {e})") from e
    if not np.issubdtype(arrays["frames"].dtype, np.floating):
        raise ValueError(f"{npz}: frames are {arrays['frames'].dtype}; expected float radians "
                         "and metres (an integer prior is in other units)")
    info_path = d / "prior.json"
    info = {}
    if info_path.exists():
        try:
            info = json.loads(info_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{info_path}: not valid JSON ({e}); expected the prior's build "
                             "report (rebuild the prior, or delete the file)") from None
        if not isinstance(info, dict):
            raise ValueError(f"{info_path}: a JSON {type(info).__name__}; expected an object, "  # noqa: TRY004
                             "the prior's build report")
    check_prior_arrays(**arrays, where=str(npz))
    return PriorDataset(**arrays, info=info)


def window_starts(seq_offsets: np.ndarray, seq_ids: np.ndarray, n: int,
                  stride: int = 1) -> np.ndarray:
    """Start frames of all windows of n frames inside the chosen sequences.

    Sequence s contributes starts seq_offsets[s] + 0, stride, 2 * stride, ... while the window
    stays inside the sequence; a sequence shorter than n contributes none.

    Args:
        seq_offsets: [S + 1] sequence boundaries in the concatenated frames.
        seq_ids: [S'] indices of the sequences to use.
        n: window length in frames (>= 1).
        stride: step between starts in frames (>= 1).

    Returns:
        [W] int32 start indices into the concatenated frames, sequence by sequence.
    """
    if n < 1 or stride < 1:
        raise ValueError(f"n = {n}, stride = {stride}; expected both >= 1 frames")
    offsets = np.asarray(seq_offsets, np.int64)
    ids = np.asarray(seq_ids, np.int64)
    lengths = offsets[ids + 1] - offsets[ids]
    counts = np.where(lengths >= n, (lengths - n) // stride + 1, 0)
    total = int(counts.sum())
    first = np.repeat(offsets[ids], counts)
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    starts = first + within * stride
    if total and starts.max() >= np.iinfo(np.int32).max:
        raise ValueError(f"{starts.max()} frames do not fit int32 window starts")
    return starts.astype(np.int32)


def gather_windows(frames: jnp.ndarray, starts: jnp.ndarray, n: int) -> jnp.ndarray:
    """A batch of windows: frames [F, A], starts [B] int, n (static) -> [B, n, A]. jit-able with
    n static; works on numpy and jax arrays."""
    idx = starts[:, None] + jnp.arange(n)[None, :]
    return jnp.take(frames, idx, axis=0)


def gather_chunks(frames: jnp.ndarray, starts: jnp.ndarray, n: int, chunk_frame: str,
                  jitter: tuple[float, float] = (0.0, 0.0),
                  eps: jnp.ndarray | None = None) -> jnp.ndarray:
    """Chunks of n frames with their anchor: the window of n + 1 frames at each start, its frame 0
    the anchor (the pose the hand is at when the chunk starts) and frames 1 .. n the chunk,
    expressed in ``chunk_frame`` (dexjax.spaces.chunk_in_frame). frames: [F, 25] physical units;
    starts: [B] starts of windows of n + 1 frames (``window_starts(..., n + 1)``) -> [B, n, 25].

    With ``eps`` [B, 6] standard normal draws, each anchor is first moved by ``jitter`` =
    (position sigma m, rotation sigma rad) (dexjax.spaces.perturb_wrist)."""
    w = gather_windows(frames, starts, n + 1)
    anchor = w[:, 0] if eps is None else perturb_wrist(w[:, 0], eps, *jitter)
    return chunk_in_frame(w[:, 1:], anchor, chunk_frame)


def chunk_stats(frames: np.ndarray, starts: np.ndarray, n: int, chunk_frame: str,
                max_chunks: int = 65536, seed: int = 0,
                jitter: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std [25] (std clipped at 1e-2) of the chunks ``gather_chunks``
    makes (with anchor ``jitter``, drawn from ``seed``), over at most ``max_chunks`` starts drawn
    without replacement (fixed seed): the normalisation of chunks in their representation."""
    starts = np.asarray(starts)
    if len(starts) == 0:
        raise ValueError("chunk_stats: no window starts given")
    rng = np.random.default_rng(seed)
    if len(starts) > max_chunks:
        starts = np.sort(rng.choice(starts, max_chunks, replace=False))
    eps = rng.standard_normal((len(starts), 6)).astype(np.float32) if any(jitter) else None
    chunks = [np.asarray(gather_chunks(jnp.asarray(frames), jnp.asarray(starts[i:i + 8192]), n,
                                       chunk_frame, jitter,
                                       None if eps is None else jnp.asarray(eps[i:i + 8192])))
              for i in range(0, len(starts), 8192)]
    return compute_stats(np.concatenate(chunks).reshape(-1, ACTION_DIM))


def normalize(x, mean, std):
    """(x - mean) / std per action dimension; x: [..., 25]."""
    return (x - mean) / std


def denormalize(x, mean, std):
    """Inverse of ``normalize``; x: [..., 25]."""
    return x * std + mean


def compute_stats(frames: np.ndarray, chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std (std clipped at 1e-2) of frames [F, A], in float64 chunks.

    Returns:
        (mean [A], std [A]) float32.
    """
    frames = np.asarray(frames)
    if frames.ndim != 2 or frames.shape[0] == 0:
        raise ValueError(f"frames has shape {frames.shape}; expected [F, A] with F >= 1")
    s = np.zeros(frames.shape[1])
    for i in range(0, len(frames), chunk):
        s += frames[i:i + chunk].astype(np.float64).sum(0)
    mean = s / len(frames)
    ss = np.zeros(frames.shape[1])
    for i in range(0, len(frames), chunk):
        ss += ((frames[i:i + chunk].astype(np.float64) - mean) ** 2).sum(0)
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(ss))):
        bad = np.flatnonzero(~np.isfinite(ss))
        raise ValueError(f"frames have NaN or infinite values in dimensions {bad.tolist()}")
    std = np.maximum(np.sqrt(ss / len(frames)), STD_FLOOR)
    return mean.astype(np.float32), std.astype(np.float32)


def split_by_sequence(num_sequences: int, val_fraction: float, seed: int) -> np.ndarray:
    """A random split of sequences: [S] int8, 0 train, 1 val.

    round(val_fraction * S) sequences go to val, but at least one when val_fraction > 0 and
    S >= 2, and never all of them.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction is {val_fraction}; expected in [0, 1)")
    n_val = int(round(val_fraction * num_sequences))
    if val_fraction > 0 and num_sequences >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, max(num_sequences - 1, 0))
    split = np.zeros(num_sequences, np.int8)
    split[np.random.default_rng(seed).permutation(num_sequences)[:n_val]] = VAL
    return split
