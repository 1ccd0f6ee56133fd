"""Errors of reconstructed actions in physical units, and the metrics log of a training run.

Shape letters: A = 25 action dims (hand 16 rad | wrist position 3 m | wrist rot6d 6).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import schema as S
from dexjax.results import atomic_write_text
from dexjax.spaces import HAND, WRIST_POS, WRIST_ROT6D, rot6d_to_matrix


def action_errors(actions: jax.Array, actions_hat: jax.Array) -> dict[str, jax.Array]:
    """Per-frame errors between two action arrays in physical (de-normalised) units.

    Args:
        actions: [..., A] true actions.
        actions_hat: [..., A] reconstructed actions.

    Returns:
        dict of [...] arrays: joint_rad (mean |error| over the 16 hand joints, radians),
        wrist_mm (mean |error| over the 3 wrist position coordinates, millimetres),
        wrist_dist_mm (Euclidean wrist position error, millimetres), rot_deg (geodesic angle
        between the wrist rotations, degrees; the reconstruction's rot6d is re-orthonormalised).
    """
    if actions.shape != actions_hat.shape or actions.shape[-1] != 25:
        raise ValueError(
            f"action_errors: expected two [..., 25] arrays of one shape, got {actions.shape} "
            f"and {actions_hat.shape}"
        )
    d = actions_hat - actions
    r = rot6d_to_matrix(actions[..., WRIST_ROT6D])
    r_hat = rot6d_to_matrix(actions_hat[..., WRIST_ROT6D])
    cos = (jnp.trace(jnp.swapaxes(r, -1, -2) @ r_hat, axis1=-2, axis2=-1) - 1.0) / 2.0
    return dict(
        joint_rad=jnp.mean(jnp.abs(d[..., HAND]), axis=-1),
        wrist_mm=1e3 * jnp.mean(jnp.abs(d[..., WRIST_POS]), axis=-1),
        wrist_dist_mm=1e3 * jnp.linalg.norm(d[..., WRIST_POS], axis=-1),
        rot_deg=jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0))),
    )


class MetricsLog:
    """Append-only JSON-lines log of training metrics (one dict per line, each with "step").

    Opening a log for a resumed run drops lines with step > ``resume_step`` (they were written
    after the checkpoint the run resumes from, and will be written again), and an unparseable
    last line (what a crash mid-append leaves) with a printed note; the kept lines are rewritten
    atomically. Opening one for a fresh run (``resume_step`` None) starts it empty.
    """

    def __init__(self, path: str | Path, resume_step: int | None = None):
        self.path = Path(path)
        rows = []
        if resume_step is not None and self.path.exists():
            rows = [r for r in read_jsonl(self.path, drop_partial_last=True)
                    if r.get(S.STEP, 0) <= resume_step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in rows))

    def write(self, row: Mapping[str, Any]) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps({k: _plain(v) for k, v in row.items()}) + "\n")

    def rows(self) -> list[dict]:
        return read_jsonl(self.path)


def read_jsonl(path: str | Path, drop_partial_last: bool = False) -> list[dict]:
    """The dicts of a JSON-lines file; a line that is not JSON raises ValueError naming the file
    and line, except, with ``drop_partial_last``, the last non-empty line, which is dropped with
    a printed note."""
    lines = [(i + 1, line) for i, line in enumerate(Path(path).read_text().splitlines())
             if line.strip()]
    rows = []
    for n, line in lines:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if drop_partial_last and n == lines[-1][0]:
                print(f"{path}:{n}: dropped the unparseable last line ({len(line)} characters, "
                      "the rest of an interrupted write)")
                break
            raise ValueError(f"{path}:{n}: not a JSON line ({e}); expected one JSON object "
                             "per line") from e
    return rows


def _plain(v: Any) -> Any:
    if isinstance(v, (jax.Array, np.ndarray, np.generic)):
        v = np.asarray(v)
        v = v.item() if v.ndim == 0 else v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v
