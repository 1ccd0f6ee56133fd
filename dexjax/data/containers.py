"""The containers that carry data between dexjax's stages, and their files (npz + JSON, no pickle).

Shape letters: T frames, K = 21 keypoints, A = 25 action dims.

- ``HandMotion``: human hand motion, the one format every source produces (dataset loaders, the
  built-in generator, the acquisition pipeline, the simulated demonstrator) and the retargeter
  consumes.
- ``Trajectory``: a robot trajectory of 25-D actions (dexjax.spaces), what the retargeter produces.
- ``Demo``: a task demonstration ready for policy training: actions, measured robot states and
  object poses on one time base.

A file is one ``.npz`` holding the arrays and a JSON string under the key ``__meta__`` (fps, kind,
free-form metadata); it loads with ``allow_pickle=False``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from dexjax.results import atomic_open
from dexjax.spaces import ACTION_DIM, OBJECT_POSE_DIM

_META_KEY = "__meta__"


def _check_shape(name: str, owner: str, arr: np.ndarray, shape: tuple) -> None:
    """shape: a tuple of ints or None (any size). Raise ValueError naming owner.field."""
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "[" + ", ".join("T" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{owner}.{name} has shape {arr.shape}; expected {want}")


def _check_length(owner: str, fields: dict[str, np.ndarray | None]) -> int:
    lengths = {k: v.shape[0] for k, v in fields.items() if v is not None}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{owner}: mismatched lengths along time: {lengths}")
    return next(iter(lengths.values()))


def _check_fps(owner: str, fps: float) -> None:
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"{owner}.fps is {fps!r}; expected a positive number of frames per second")


@dataclasses.dataclass(frozen=True)
class HandMotion:
    """Human hand motion.

    Attributes:
        keypoints: [T, 21, 3] metres, MANO order (dexjax.spaces.KEYPOINTS), in the wrist frame
            (origin at keypoint 0, axes those of ``wrist_quat``). NaN marks a missing frame.
        wrist_pos: [T, 3] metres, world frame; world keypoint = wrist_pos + R(wrist_quat) @ kp.
        wrist_quat: [T, 4] (w, x, y, z), world <- wrist.
        fps: frames per second.
        object_pose: optional [T, 7] object position (m) + quaternion (w, x, y, z), world frame.
        meta: free-form JSON-serialisable metadata (source, subject, sequence name, ...).
    """

    keypoints: np.ndarray
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    fps: float
    object_pose: np.ndarray | None = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        owner = f"HandMotion({self.meta.get('name', '?')})"
        _check_shape("keypoints", owner, np.asarray(self.keypoints), (None, 21, 3))
        _check_shape("wrist_pos", owner, np.asarray(self.wrist_pos), (None, 3))
        _check_shape("wrist_quat", owner, np.asarray(self.wrist_quat), (None, 4))
        if self.object_pose is not None:
            _check_shape("object_pose", owner, np.asarray(self.object_pose), (None, OBJECT_POSE_DIM))
        _check_length(owner, {"keypoints": np.asarray(self.keypoints),
                              "wrist_pos": np.asarray(self.wrist_pos),
                              "wrist_quat": np.asarray(self.wrist_quat),
                              "object_pose": None if self.object_pose is None
                              else np.asarray(self.object_pose)})
        _check_fps(owner, self.fps)

    @property
    def num_frames(self) -> int:
        return int(np.asarray(self.keypoints).shape[0])

    @classmethod
    def from_wrist_frame_keypoints(cls, keypoints: np.ndarray, fps: float, **kw) -> "HandMotion":
        """Keypoints already in the hand's own frame (as in ../shared/data): identity wrist pose."""
        t = np.asarray(keypoints).shape[0]
        quat = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (t, 1))
        return cls(np.asarray(keypoints, float), np.zeros((t, 3)), quat, fps, **kw)


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A robot trajectory.

    Attributes:
        actions: [T, 25] (dexjax.spaces layout: joints rad | wrist pos m | wrist rot6d).
        fps: frames per second.
        meta: free-form JSON-serialisable metadata.
        extras: optional per-frame arrays with T first (e.g. fingertip_residual [T, 5] metres,
            converged [T, 5] bool).
    """

    actions: np.ndarray
    fps: float
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        owner = f"Trajectory({self.meta.get('name', '?')})"
        _check_shape("actions", owner, np.asarray(self.actions), (None, ACTION_DIM))
        _check_length(owner, {"actions": np.asarray(self.actions),
                              **{k: np.asarray(v) for k, v in self.extras.items()}})
        _check_fps(owner, self.fps)

    @property
    def num_frames(self) -> int:
        return int(np.asarray(self.actions).shape[0])


@dataclasses.dataclass(frozen=True)
class Demo:
    """One task demonstration on one time base.

    Attributes:
        actions: [T, 25] commanded actions.
        robot_state: [T, 25] measured robot state (same layout as actions).
        object_pose: [T, 7] object position (m) + quaternion (w, x, y, z), world frame.
        fps: frames per second.
        meta: free-form metadata (name, seed, validation result, ...).
    """

    actions: np.ndarray
    robot_state: np.ndarray
    object_pose: np.ndarray
    fps: float
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        owner = f"Demo({self.meta.get('name', '?')})"
        _check_shape("actions", owner, np.asarray(self.actions), (None, ACTION_DIM))
        _check_shape("robot_state", owner, np.asarray(self.robot_state), (None, ACTION_DIM))
        _check_shape("object_pose", owner, np.asarray(self.object_pose), (None, OBJECT_POSE_DIM))
        _check_length(owner, {"actions": np.asarray(self.actions),
                              "robot_state": np.asarray(self.robot_state),
                              "object_pose": np.asarray(self.object_pose)})
        _check_fps(owner, self.fps)

    @property
    def num_frames(self) -> int:
        return int(np.asarray(self.actions).shape[0])


_KINDS = {"HandMotion": HandMotion, "Trajectory": Trajectory, "Demo": Demo}


def save(path: str | Path, item: HandMotion | Trajectory | Demo) -> Path:
    """Write ``item`` to ``path`` (.npz), atomically (dexjax.results.atomic_open). Returns the
    path written."""
    path = Path(path)
    kind = type(item).__name__
    if kind not in _KINDS:
        raise TypeError(f"cannot save {kind}; expected one of {sorted(_KINDS)}")
    arrays: dict[str, np.ndarray] = {}
    meta = {"kind": kind, "fps": float(item.fps), "meta": item.meta, "extras": []}
    for f in dataclasses.fields(item):
        value = getattr(item, f.name)
        if f.name in ("fps", "meta") or value is None:
            continue
        if f.name == "extras":
            for k, v in value.items():
                arrays[f"extras/{k}"] = np.asarray(v)
                meta["extras"].append(k)
        else:
            arrays[f.name] = np.asarray(value)
    arrays[_META_KEY] = np.asarray(json.dumps(meta))
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def load_npy(path: str | Path) -> np.ndarray:
    """The array of a NumPy ``.npy`` file of real numbers, or ValueError naming the file when it
    is no .npy array (a text file named .npy, a pickle, a truncated file) or not real numbers."""
    try:
        a = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: not a NumPy .npy array file ({type(e).__name__}: "
                         f"{str(e)[:120]})") from None
    if not isinstance(a, np.ndarray) or not (np.issubdtype(a.dtype, np.integer)
                                             or np.issubdtype(a.dtype, np.floating)):
        kind = "an .npz archive" if not isinstance(a, np.ndarray) else f"dtype {a.dtype}"
        raise ValueError(f"{path}: holds {kind}; expected an array of real numbers")
    return a


def load(path: str | Path, expect: type | None = None):
    """Read a file written by ``save``. ``expect`` (a class) checks the kind.

    Raises ValueError naming the file when it is corrupt, truncated or of another kind.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError on truncated data
        raise ValueError(f"{path}: not a readable dexjax .npz file ({type(e).__name__}: {e})") from e
    if _META_KEY not in arrays:
        raise ValueError(f"{path}: no '{_META_KEY}' entry; not a file written by dexjax.data.save")
    try:
        meta = json.loads(str(arrays.pop(_META_KEY)))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: its '{_META_KEY}' entry is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or "fps" not in meta:
        raise ValueError(f"{path}: its '{_META_KEY}' entry is {str(meta)[:80]!r}; expected a JSON "
                         "object with kind and fps (a file written by dexjax.data.save)")
    cls = _KINDS.get(meta.get("kind"))
    if cls is None:
        raise ValueError(f"{path}: unknown kind {meta.get('kind')!r}")
    if expect is not None and cls is not expect:
        raise ValueError(f"{path}: holds a {cls.__name__}, expected a {expect.__name__}")
    kwargs: dict[str, Any] = {"fps": meta["fps"], "meta": meta.get("meta", {})}
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(k for k in arrays if k not in fields and not k.startswith("extras/"))
    if cls is Trajectory:
        kwargs["extras"] = {k: arrays.pop(f"extras/{k}") for k in meta.get("extras", [])}
        # per-frame arrays stored beside the actions (e.g. `dexjax retarget` output) are extras
        for k in unknown:
            value = arrays.pop(k)
            if kwargs["extras"].get(k) is None:
                kwargs["extras"][k] = value
    elif unknown:
        raise ValueError(f"{path}: unexpected arrays {unknown} for a {cls.__name__}")
    kwargs.update(arrays)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from e
