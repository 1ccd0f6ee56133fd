"""dexjax demos and kept evaluation episodes as a LeRobotDataset v3.0 folder, with an H.264
video where a renderer runs (dexjax.lerobot)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dexjax.analysis.results import load_results
from dexjax.analysis.rollouts import find_rollouts
from dexjax.analysis.video import FrameRenderer, replay, replay_steps, write_mp4
from dexjax.data.preprocess import check_finite_frames
from dexjax.lerobot.layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_PATH,
    INDEX_FEATURES,
    INFO_PATH,
    ROBOT_TYPE,
    STATS_PATH,
    TASK,
    TASKS_PATH,
    VECTORS,
    VIDEO_PATH,
    Episode,
    ImageStats,
    feature_stats,
    require_pyarrow,
)
from dexjax.results import atomic_open, atomic_write_text
from dexjax.sim.cenv import CEnv
from dexjax.sim.demos import load_demos, task_config
from dexjax.sim.task import EnvConfig
from dexjax.spaces import ACTION_DIM, OBJ_POS, OBJECT_POSE_DIM

# ---------------------------------------------------------------------------- episodes to export


def demo_episodes(demos_dir: str | Path) -> tuple[list[Episode], float, Any]:
    """The demos of a ``dexjax demos make`` folder that passed validation, as episodes.

    Returns:
        (episodes, fps, the task's EnvConfig).
    """

    demos, index = load_demos(demos_dir)
    records = {r["name"]: r for r in index["demos"]}
    out = []
    for d in demos:
        r = records[d.meta["name"]]
        meta = {"name": r["name"], "passed": bool(r["passed"]),
                "success": bool(r.get("success", False)),
                "final_distance_m": float(r.get("final_dist_goal", float("nan")))}
        actions = np.asarray(d.actions, float)
        out.append(Episode(actions, np.asarray(d.robot_state, float),
                           np.asarray(d.object_pose, float), meta,
                           (np.asarray(d.object_pose[0, OBJ_POS], float), actions[0], 0)))
    return out, float(index["fps"]), task_config(index)


def rollout_episodes(results_dir: str | Path) -> tuple[list[Episode], float, Any]:
    """The episodes an evaluation kept (``<run>/rollouts/*.npz`` of every run under
    ``results_dir``, dexjax.analysis.rollouts), replayed in C MuJoCo for their states.

    Returns:
        (episodes, fps, the task's EnvConfig). ValueError when there are none, when they differ
        in fps or task, or when one holds simulator states instead of actions.
    """

    found = find_rollouts(load_results(results_dir))
    if not found:
        raise ValueError(f"{results_dir}: no kept episodes (rollouts/*.npz); `dexjax evaluate "
                         "--keep-rollouts N --out DIR` keeps them")
    fps = {r.fps for r in found}
    # one task: the noise scale of each evaluation changes the observations, not the replay
    tasks = {None if r.env_cfg is None else dataclasses.replace(r.env_cfg, noise_scale=0.0)
             for r in found}
    if len(fps) > 1 or len(tasks) > 1:
        raise ValueError(f"{results_dir}: the kept episodes have {len(fps)} frame rates and "
                         f"{len(tasks)} tasks; expected one of each (export one evaluation)")
    env_cfg = tasks.pop() or EnvConfig()
    env = CEnv(env_cfg)
    out = []
    for r in found:
        if r.actions is None:
            raise ValueError(f"episode {r.label!r} holds simulator states, not actions; expected "
                             "executed actions [T, 25] to replay")
        seed = int(r.meta.get("seed", 0) or 0)
        rep = replay(env, r.actions, r.cube_pos, r.start, seed)
        meta = {"name": r.label, **{k: r.meta[k] for k in ("policy", "noise_scale", "episode",
                                                           "success", "final_distance_m")
                                    if k in r.meta}}
        out.append(Episode(np.asarray(r.actions, float), rep.robot_state, rep.object_pose, meta,
                           (np.asarray(r.cube_pos, float), r.start, seed)))
    return out, fps.pop(), env_cfg


# ------------------------------------------------------------------------------------- writing


def _features(fps: int, video: tuple[str, Any] | None) -> dict[str, dict]:
    """info.json's features; video: (key, VideoConfig) or None."""
    feats: dict[str, dict] = {k: {"dtype": "float32", "shape": [len(n)], "names": list(n)}
                              for k, n in VECTORS.items()}
    if video is not None:
        key, cfg = video
        feats[key] = {"dtype": "video", "shape": [cfg.height, cfg.width, 3],
                      "names": ["height", "width", "channels"],
                      "info": {"video.height": cfg.height, "video.width": cfg.width,
                               "video.codec": "h264", "video.pix_fmt": "yuv420p",
                               "video.is_depth_map": False, "video.fps": fps,
                               "video.channels": 3, "has_audio": False}}
    feats.update({k: {"dtype": d, "shape": [1], "names": None} for k, d in INDEX_FEATURES.items()})
    return feats


def _hf_metadata(features: dict[str, dict]) -> bytes:
    """The ``huggingface`` schema metadata `datasets` writes beside a table: its features."""
    hf: dict[str, dict] = {}
    for k, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        hf[k] = value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0],
                                                   "_type": "List"}
    return json.dumps({"info": {"features": hf}}).encode()


@contextlib.contextmanager
def _writing(path: Path):
    """An OSError while writing ``path`` (disk full, no permission) as one naming the file."""
    try:
        yield
    except OSError as e:
        reason = e.strerror or str(e) or type(e).__name__
        raise OSError(e.errno, f"{path}: the LeRobot export could not write this file "
                               f"({reason}); expected a writable folder with free space") from None


def _write_parquet(path: Path, table) -> None:
    _, pq = require_pyarrow()
    with _writing(path), atomic_open(path, "wb") as fh:
        pq.write_table(table, fh)


def data_table(episodes: list[Episode], fps: float, features: dict[str, dict]):
    """The per-frame table (data/chunk-000/file-000.parquet) as a pyarrow Table."""
    pa, _ = require_pyarrow()
    cols: dict[str, Any] = {}
    arrays = {"observation.state": [e.state for e in episodes],
              "observation.object_pose": [e.object_pose for e in episodes],
              "action": [e.actions for e in episodes]}
    for key, names in VECTORS.items():
        x = np.concatenate(arrays[key]).astype(np.float32)
        cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), len(names))
    frame = np.concatenate([np.arange(e.length) for e in episodes])
    cols["timestamp"] = pa.array((frame / fps).astype(np.float32))
    cols["frame_index"] = pa.array(frame.astype(np.int64))
    cols["episode_index"] = pa.array(np.repeat(np.arange(len(episodes)),
                                               [e.length for e in episodes]).astype(np.int64))
    cols["index"] = pa.array(np.arange(len(frame), dtype=np.int64))
    cols["task_index"] = pa.array(np.zeros(len(frame), np.int64))
    table = pa.table(cols)
    return table.replace_schema_metadata({"huggingface": _hf_metadata(features)})


def tasks_table(tasks: list[str]):
    """meta/tasks.parquet as pandas' ``to_parquet`` writes a frame with the task strings as its
    index (LeRobot reads it with ``pd.read_parquet``)."""
    pa, _ = require_pyarrow()
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def frame_stats(episodes: list[Episode], fps: float) -> dict[str, np.ndarray]:
    """The per-frame arrays the statistics are taken over, [N, D] each (the vector features,
    then timestamp, frame_index, episode_index, index, task_index as [N, 1])."""
    frame = np.concatenate([np.arange(e.length) for e in episodes])
    ep = np.repeat(np.arange(len(episodes)), [e.length for e in episodes])
    return {"observation.state": np.concatenate([e.state for e in episodes]).astype(np.float32),
            "observation.object_pose": np.concatenate([e.object_pose for e in episodes])
            .astype(np.float32),
            "action": np.concatenate([e.actions for e in episodes]).astype(np.float32),
            "timestamp": (frame / fps).astype(np.float32)[:, None],
            "frame_index": frame[:, None], "episode_index": ep[:, None],
            "index": np.arange(len(frame))[:, None], "task_index": np.zeros((len(frame), 1))}


def episodes_table(episodes: list[Episode], fps: float, video_key: str | None,
                   per_episode: list[dict[str, dict]]):
    """meta/episodes/chunk-000/file-000.parquet: one row per episode (LeRobot's columns, then
    ``dexjax/<key>`` of each episode's meta)."""
    pa, _ = require_pyarrow()
    lengths = np.array([e.length for e in episodes], np.int64)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    n = len(episodes)
    cols: dict[str, Any] = {
        "episode_index": pa.array(np.arange(n, dtype=np.int64)),
        "tasks": pa.array([[TASK]] * n, pa.list_(pa.string())),
        "length": pa.array(lengths),
        "data/chunk_index": pa.array(np.zeros(n, np.int64)),
        "data/file_index": pa.array(np.zeros(n, np.int64)),
        "dataset_from_index": pa.array(starts), "dataset_to_index": pa.array(ends),
    }
    if video_key is not None:
        cols[f"videos/{video_key}/chunk_index"] = pa.array(np.zeros(n, np.int64))
        cols[f"videos/{video_key}/file_index"] = pa.array(np.zeros(n, np.int64))
        cols[f"videos/{video_key}/from_timestamp"] = pa.array(starts / fps)
        cols[f"videos/{video_key}/to_timestamp"] = pa.array(ends / fps)
    for feature in per_episode[0]:
        for stat in per_episode[0][feature]:
            cols[f"stats/{feature}/{stat}"] = pa.array([s[feature][stat] for s in per_episode])
    cols["meta/episodes/chunk_index"] = pa.array(np.zeros(n, np.int64))
    cols["meta/episodes/file_index"] = pa.array(np.zeros(n, np.int64))
    for key in dict.fromkeys(k for e in episodes for k in e.meta):
        cols[f"dexjax/{key}"] = pa.array([e.meta.get(key) for e in episodes])
    return pa.table(cols)


def _episode_stats(episodes: list[Episode], fps: float) -> list[dict[str, dict]]:
    out = []
    for i, e in enumerate(episodes):
        arrays = frame_stats([e], fps)
        arrays["episode_index"] = np.full((e.length, 1), i)
        out.append({k: feature_stats(v) for k, v in arrays.items()})
    return out


def write_lerobot(out_dir: str | Path, episodes: list[Episode], fps: float, env_cfg: Any = None,
                  video_cfg: Any = None, log: Callable[[str], None] = print) -> Path:
    """Write ``episodes`` as a LeRobotDataset v3.0 folder (module docstring).

    Args:
        out_dir: the dataset folder (its old info.json is removed first, written again last).
        episodes: at least one.
        fps: frames per second, a whole number (LeRobot stores it as an int).
        env_cfg: the task (an EnvConfig) to replay the episodes in for the video.
        video_cfg: a dexjax.analysis.video.VideoConfig to render
            ``observation.images.<camera>`` with, or None for no video.
        log: progress lines.

    Returns:
        The info.json path.
    """
    if not episodes:
        raise ValueError("no episodes to export; expected at least one")
    if not (math.isfinite(fps) and fps > 0 and float(fps).is_integer()):
        raise ValueError(f"fps is {fps!r}; expected a whole number of frames per second "
                         "(LeRobot stores fps as an int)")
    for e in episodes:
        for field, width in (("actions", ACTION_DIM), ("state", ACTION_DIM),
                             ("object_pose", OBJECT_POSE_DIM)):
            a = np.asarray(getattr(e, field))
            if a.shape != (e.length, width):
                raise ValueError(f"episode {e.meta.get('name', '?')!r}: {field} has shape "
                                 f"{a.shape}; expected [{e.length}, {width}]")
            # a NaN row would be stored, and refused by any reader (our import among them)
            check_finite_frames(e.meta.get("name", "?"), field, a)
    out = Path(out_dir)
    (out / INFO_PATH).unlink(missing_ok=True)
    fps_i = int(fps)
    video_key = None if video_cfg is None else f"observation.images.{video_cfg.camera}"
    features = _features(fps_i, None if video_cfg is None else (video_key, video_cfg))
    stats = {k: feature_stats(v) for k, v in frame_stats(episodes, fps).items()}
    if video_cfg is not None:
        video_path = out / VIDEO_PATH.format(video_key=video_key, chunk_index=0, file_index=0)
        with _writing(video_path):
            stats[video_key], per_video = write_video(video_path, episodes, fps, env_cfg,
                                                      video_cfg)
        log(f"video: {sum(e.length for e in episodes)} frames of {video_key}")
    per_episode = _episode_stats(episodes, fps)
    if video_cfg is not None:
        for s, v in zip(per_episode, per_video):
            s[video_key] = v
    _write_parquet(out / DATA_PATH.format(chunk_index=0, file_index=0),
                   data_table(episodes, fps, features))
    _write_parquet(out / EPISODES_PATH, episodes_table(episodes, fps, video_key, per_episode))
    _write_parquet(out / TASKS_PATH, tasks_table([TASK]))
    with _writing(out / STATS_PATH):
        atomic_write_text(out / STATS_PATH, json.dumps(stats, indent=2) + "\n")
    total = sum(e.length for e in episodes)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
            "total_episodes": len(episodes), "total_frames": total, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps_i,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video_cfg is not None else None, "features": features}
    with _writing(out / INFO_PATH):
        return atomic_write_text(out / INFO_PATH, json.dumps(info, indent=4) + "\n")


def write_video(path: Path, episodes: list[Episode], fps: float, env_cfg: Any,
                cfg: Any) -> tuple[dict, list[dict]]:
    """Render every episode (replayed in C MuJoCo from its start) into one mp4, one after the
    other, frame t before action t. Returns (the camera's stats, per-episode stats)."""

    env = CEnv(env_cfg) if env_cfg is not None else CEnv()
    total, per_episode = ImageStats(), []

    def frames(render):
        for e in episodes:
            one = ImageStats()
            cube, start, seed = e.replay
            for frame, _, _ in replay_steps(env, e.actions, cube, start, seed, render):
                total.add(frame)
                one.add(frame)
                yield frame
            per_episode.append(one.stats())

    with FrameRenderer(env.model, cfg) as render:
        write_mp4(path, frames(render), fps)
    return total.stats(), per_episode


