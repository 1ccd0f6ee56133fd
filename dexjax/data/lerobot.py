"""LeRobotDataset v3.0 out and in: dexjax demos or evaluation episodes as a LeRobot dataset folder,
and a LeRobot dataset of a hand of our layout as a dexjax demos folder.

The folder (LeRobot's codebase_version "v3.0", as ``LeRobotDataset.create`` + ``save_episode``
write it; everything in chunk 0, file 0):

    meta/info.json                            fps, features (dtype, shape, names), totals, paths
    meta/stats.json                           min, max, mean, std, count, q01..q99 per feature
    meta/tasks.parquet                        task_index, the task string as the pandas index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, data and video
                                              ranges, per-episode stats, dexjax/* metadata
    data/chunk-000/file-000.parquet           one row per frame (below)
    videos/observation.images.<camera>/chunk-000/file-000.mp4   every episode, one after the
                                              other (H.264), where a renderer runs

Per frame t of an episode: observation.state [25] and observation.object_pose [7], measured
*before* action [25] t (the dexjax.spaces layout; names carry the units: ``thumb_cmc_rad`` ...,
``wrist_x_m`` ..., ``wrist_rot6d_r00`` ... (rot6d = [R[:, 0], R[:, 1]] of world <- wrist, unitless),
``object_x_m`` ..., ``object_qw`` ...), timestamp t / fps (s), frame_index, episode_index, index
(global frame), task_index. Values are float32, LeRobot's convention. info.json is written last:
a folder is complete only when it has one.

Demos export as they are (``dexjax demos make``: actions, the robot state measured in the
validation replay, the processed object track). Evaluation episodes (kept by ``dexjax evaluate``
as executed actions) are replayed in C MuJoCo (dexjax.analysis.video.replay, which reproduces a
C-MuJoCo episode exactly) for their clean measured states; the noisy observations the policy saw
are not kept. Import reads such a folder back (the layout is checked feature by feature) and puts
the episodes through ``dexjax demos``' validation (dexjax.sim.demos: check_demo, the open-loop
replay with the lift and final-position tests, the task from the passed demos), and with
``preprocess`` first through its resampling, filtering and DTW alignment.

Needs pyarrow (the optional extra ``dexjax[lerobot]``); videos need ``dexjax[video]``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dexjax.results import atomic_open, atomic_write_text
from dexjax.spaces import ACTION_DIM, HAND_JOINTS, OBJECT_POSE_DIM

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "dexjax_hand_16dof"
TASK = "pick up the cube and place it at the goal"
CHUNKS_SIZE = 1000  # LeRobot's default: files per chunk
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INSTALL = "pip install 'dexjax[lerobot]' (pyarrow)"

STATE_NAMES: tuple[str, ...] = (
    tuple(f"{j}_rad" for j in HAND_JOINTS)
    + ("wrist_x_m", "wrist_y_m", "wrist_z_m")
    + tuple(f"wrist_rot6d_r{i}{j}" for j in range(2) for i in range(3))
)
"""The 25 names of observation.state and action: joints (rad), wrist position (m, world), wrist
rotation as rot6d (entries R[i, j] of world <- wrist, columns 0 and 1)."""

OBJECT_POSE_NAMES: tuple[str, ...] = ("object_x_m", "object_y_m", "object_z_m",
                                      "object_qw", "object_qx", "object_qy", "object_qz")
"""The 7 names of observation.object_pose: position (m, world), unit quaternion (w, x, y, z)."""

VECTORS: dict[str, tuple[str, ...]] = {
    "observation.state": STATE_NAMES,
    "observation.object_pose": OBJECT_POSE_NAMES,
    "action": STATE_NAMES,
}
"""The float32 vector features of a dataset of our layout and their names."""

INDEX_FEATURES: dict[str, str] = {"timestamp": "float32", "frame_index": "int64",
                                  "episode_index": "int64", "index": "int64",
                                  "task_index": "int64"}
"""LeRobot's default per-frame features and their dtypes (shape [1], no names)."""


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode of a dataset.

    Attributes:
        actions: [T, 25] (dexjax.spaces layout).
        state: [T, 25] measured robot state before each action.
        object_pose: [T, 7] object position (m) + quaternion (w, x, y, z) before each action.
        meta: JSON scalars kept as ``dexjax/<key>`` columns of the episodes table (name, passed,
            success, final distance, policy, noise, ...).
        replay: how to replay it for a video: (cube_pos [3] m, start [25] or None, seed).
    """

    actions: np.ndarray
    state: np.ndarray
    object_pose: np.ndarray
    meta: dict[str, Any]
    replay: tuple[np.ndarray, np.ndarray | None, int]

    @property
    def length(self) -> int:
        return len(self.actions)


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise RuntimeError(f"LeRobot datasets need pyarrow, which is not installed; {INSTALL}") \
            from e
    return pa, pq


# ---------------------------------------------------------------------------- episodes to export


def demo_episodes(demos_dir: str | Path) -> tuple[list[Episode], float, Any]:
    """The demos of a ``dexjax demos make`` folder that passed validation, as episodes.

    Returns:
        (episodes, fps, the task's EnvConfig).
    """
    from dexjax.sim.demos import load_demos, task_config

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
                           (np.asarray(d.object_pose[0, :3], float), actions[0], 0)))
    return out, float(index["fps"]), task_config(index)


def rollout_episodes(results_dir: str | Path) -> tuple[list[Episode], float, Any]:
    """The episodes an evaluation kept (``<run>/rollouts/*.npz`` of every run under
    ``results_dir``, dexjax.analysis.rollouts), replayed in C MuJoCo for their states.

    Returns:
        (episodes, fps, the task's EnvConfig). ValueError when there are none, when they differ
        in fps or task, or when one holds simulator states instead of actions.
    """
    from dexjax.analysis.results import load_results
    from dexjax.analysis.rollouts import find_rollouts
    from dexjax.analysis.video import replay
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.task import EnvConfig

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


# ---------------------------------------------------------------------------------- statistics


def feature_stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's statistics of one feature over frames: x [N, D] -> min, max, mean, std
    (population), count [1] and the quantiles q01, q10, q50, q90, q99, each [D]."""
    x = np.asarray(x, np.float64)
    out: dict[str, list] = {"min": x.min(0).tolist(), "max": x.max(0).tolist(),
                            "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
                            "count": [len(x)]}
    for q in QUANTILES:
        out[f"q{round(100 * q):02d}"] = np.quantile(x, q, axis=0).tolist()
    return out


class ImageStats:
    """Running statistics of uint8 RGB frames, as LeRobot keeps them for a camera: per channel
    over all pixels, scaled to [0, 1], each [3, 1, 1]; count = number of frames. Quantiles are
    exact (from 256-bin histograms)."""

    def __init__(self):
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        """frame: [H, W, 3] uint8."""
        for c in range(3):
            self.hist[c] += np.bincount(frame[..., c].ravel(), minlength=256)
        self.frames += 1

    def stats(self) -> dict[str, list]:
        v = np.arange(256) / 255.0
        n = self.hist.sum(1)
        mean = (self.hist * v).sum(1) / n
        std = np.sqrt((self.hist * (v - mean[:, None]) ** 2).sum(1) / n)
        cdf = np.cumsum(self.hist, 1) / n[:, None]

        def col(a):
            return np.asarray(a, float).reshape(3, 1, 1).tolist()

        out = {"min": col([v[np.nonzero(h)[0][0]] for h in self.hist]),
               "max": col([v[np.nonzero(h)[0][-1]] for h in self.hist]),
               "mean": col(mean), "std": col(std), "count": [self.frames]}
        for q in QUANTILES:
            out[f"q{round(100 * q):02d}"] = col([v[np.searchsorted(c, q)] for c in cdf])
        return out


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


def _write_parquet(path: Path, table) -> None:
    _, pq = _pyarrow()
    with atomic_open(path, "wb") as fh:
        pq.write_table(table, fh)


def data_table(episodes: list[Episode], fps: float, features: dict[str, dict]):
    """The per-frame table (data/chunk-000/file-000.parquet) as a pyarrow Table."""
    pa, _ = _pyarrow()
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
    pa, _ = _pyarrow()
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
    pa, _ = _pyarrow()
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
    out = Path(out_dir)
    (out / INFO_PATH).unlink(missing_ok=True)
    fps_i = int(fps)
    video_key = None if video_cfg is None else f"observation.images.{video_cfg.camera}"
    features = _features(fps_i, None if video_cfg is None else (video_key, video_cfg))
    stats = {k: feature_stats(v) for k, v in frame_stats(episodes, fps).items()}
    if video_cfg is not None:
        stats[video_key], per_video = write_video(out / VIDEO_PATH.format(
            video_key=video_key, chunk_index=0, file_index=0), episodes, fps, env_cfg, video_cfg)
        log(f"video: {sum(e.length for e in episodes)} frames of {video_key}")
    per_episode = _episode_stats(episodes, fps)
    if video_cfg is not None:
        for s, v in zip(per_episode, per_video):
            s[video_key] = v
    _write_parquet(out / DATA_PATH.format(chunk_index=0, file_index=0),
                   data_table(episodes, fps, features))
    _write_parquet(out / EPISODES_PATH, episodes_table(episodes, fps, video_key, per_episode))
    _write_parquet(out / TASKS_PATH, tasks_table([TASK]))
    atomic_write_text(out / STATS_PATH, json.dumps(stats, indent=2) + "\n")
    total = sum(e.length for e in episodes)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
            "total_episodes": len(episodes), "total_frames": total, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps_i,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video_cfg is not None else None, "features": features}
    return atomic_write_text(out / INFO_PATH, json.dumps(info, indent=4) + "\n")


def write_video(path: Path, episodes: list[Episode], fps: float, env_cfg: Any,
                cfg: Any) -> tuple[dict, list[dict]]:
    """Render every episode (replayed in C MuJoCo from its start) into one mp4, one after the
    other, frame t before action t. Returns (the camera's stats, per-episode stats)."""
    from dexjax.analysis.video import FrameRenderer, replay_steps, write_mp4
    from dexjax.sim.cenv import CEnv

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


# ------------------------------------------------------------------------------------- reading


def check_layout(info: dict, root: str | Path = "") -> None:
    """Raise ValueError naming the feature unless ``info`` (a dataset's meta/info.json) is a
    LeRobot v3.0 dataset of our layout: observation.state and action float [25],
    observation.object_pose float [7], names (where given) those of STATE_NAMES /
    OBJECT_POSE_NAMES."""
    where = f"{root}: " if root else ""
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise ValueError(f"{where}codebase_version is {version!r}; expected {CODEBASE_VERSION!r} "
                         "(LeRobot's dataset converter upgrades older datasets)")
    feats = info.get("features", {})
    for key, names in VECTORS.items():
        if key not in feats:
            raise ValueError(f"{where}feature {key!r} is missing; expected float [{len(names)}] "
                             f"(dexjax's layout: {names[0]}, ...); the dataset has "
                             f"{sorted(feats)}")
        ft = feats[key]
        if list(ft.get("shape", [])) != [len(names)]:
            raise ValueError(f"{where}feature {key!r} has shape {ft.get('shape')}; expected "
                             f"[{len(names)}] (dexjax's layout)")
        if ft.get("dtype") not in ("float32", "float64"):
            raise ValueError(f"{where}feature {key!r} has dtype {ft.get('dtype')!r}; expected "
                             "float32 or float64")
        given = ft.get("names")
        if isinstance(given, dict):  # LeRobot also allows {"axes": [...]}
            given = next(iter(given.values()), None)
        if given is not None and list(given) != list(names):
            bad = next((i for i, (a, b) in enumerate(zip(given, names)) if a != b),
                       min(len(given), len(names)))
            raise ValueError(f"{where}feature {key!r} entry {bad} is named "
                             f"{list(given)[bad] if bad < len(given) else None!r}; expected "
                             f"{names[bad]!r} (dexjax's layout: {', '.join(names)})")


def read_lerobot(root: str | Path) -> tuple[list[Episode], float, dict]:
    """The episodes of a LeRobot v3.0 dataset of our layout (check_layout), read with pyarrow
    from every data file; episode boundaries from the frames' episode_index (ordered by index).

    Returns:
        (episodes, fps, info). Each episode's meta holds its ``dexjax/*`` columns where the
        episodes table has them (a dataset dexjax wrote), else ``name`` = episode_NNN.
    """
    pa, pq = _pyarrow()
    root = Path(root)
    if not (root / INFO_PATH).is_file():
        raise ValueError(f"{root}: no {INFO_PATH}; expected a LeRobot v3.0 dataset folder")
    info = json.loads((root / INFO_PATH).read_text())
    check_layout(info, root)
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{root}: no data/*/*.parquet files")
    cols = ["index", "episode_index", *VECTORS]
    table = pa.concat_tables([pq.read_table(f, columns=cols) for f in files])
    order = np.argsort(np.asarray(table.column("index")), kind="stable")
    ep = np.asarray(table.column("episode_index"))[order]
    vec = {k: np.asarray(table.column(k).combine_chunks().flatten()).reshape(len(ep), -1)[order]
           for k in VECTORS}
    metas = _episode_metas(root)
    episodes = []
    for i in dict.fromkeys(ep.tolist()):
        rows = ep == i
        meta = metas.get(i, {"name": f"episode_{i:03d}"})
        o = vec["observation.object_pose"][rows].astype(float)
        a = vec["action"][rows].astype(float)
        episodes.append(Episode(a, vec["observation.state"][rows].astype(float), o, meta,
                                (o[0, :3], a[0], 0)))
    return episodes, float(info["fps"]), info


def _episode_metas(root: Path) -> dict[int, dict]:
    """episode_index -> its ``dexjax/*`` columns (prefix dropped) from meta/episodes/*."""
    _, pq = _pyarrow()
    out: dict[int, dict] = {}
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        t = pq.read_table(f)
        keys = [k for k in t.column_names if k.startswith("dexjax/")]
        if not keys:
            continue
        for row in t.select(["episode_index", *keys]).to_pylist():
            i = int(row.pop("episode_index"))
            out[i] = {k.split("/", 1)[1]: v for k, v in row.items()}
    return out


# ------------------------------------------------------------------------------------- import


def _validate(env, actions: np.ndarray, object_pose: np.ndarray, tol: float) -> dict:
    """The validation of dexjax.sim.demos.make_demos: replay ``actions`` open loop from the first
    action with the cube at its recorded start; passed when the physics stays finite, the cube
    is lifted and its final position is within ``tol`` m of the recorded final position.
    Returns the record fields and ``robot_state`` [T, 25] measured in the replay."""
    robot, _, met = env.replay(actions, cube_pos=object_pose[0, :3], start=actions[0])
    final = env.measure()[1][:3]
    err = float(np.linalg.norm(final - object_pose[-1, :3]))
    reasons = []
    if met["nan"]:
        reasons.append("NaN in the physics")
    if not met["lifted"]:
        reasons.append("cube not lifted")
    if err >= tol:
        reasons.append(f"final object position {err * 1000:.0f} mm from the recorded one "
                       f"(tolerance {tol * 1000:.0f} mm)")
    return {"passed": not reasons, "reason": "; ".join(reasons),
            "recorded_final_pos": object_pose[-1, :3].tolist(), "replay_final_pos": final.tolist(),
            "replay_error": err, "lifted": bool(met["lifted"]), "nan": bool(met["nan"]),
            "robot_state": robot}


def import_lerobot(root: str | Path, out_dir: str | Path, preprocess: bool = False,
                   cfg: Any = None, log: Callable[[str], None] = print) -> dict:
    """A LeRobot v3.0 dataset of our layout -> a dexjax demos folder (dexjax.sim.demos layout),
    through ``dexjax demos``' checks and validation; ``dexjax demos show`` and training read it.

    Without ``preprocess`` the episodes are taken as processed demos (as dexjax exports them):
    the dataset's fps must be the control rate, and robot_state is the dataset's
    observation.state. With ``preprocess`` they are first resampled to the control rate,
    filtered and DTW-aligned (dexjax.sim.demos.preprocess), and robot_state is measured in the
    validation replay, as ``dexjax demos make`` does.

    Args:
        root: the LeRobot dataset folder.
        out_dir: the demos folder to write (index.json last).
        preprocess: run steps 2-4 of dexjax.sim.demos first.
        cfg: a dexjax.sim.demos.DemosConfig (default DemosConfig()): control rate, filter,
            DTW band, validation tolerance and the task's EnvConfig.
        log: progress lines.

    Returns:
        The index (also in ``<out_dir>/index.json``).
    """
    from dexjax.configs import to_dict
    from dexjax.data.containers import Demo, Trajectory
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.demos import DemosConfig, check_demo, mean_start_action, write_dataset

    cfg = DemosConfig() if cfg is None else cfg
    episodes, fps, info = read_lerobot(root)
    names = [str(e.meta.get("name", f"episode_{i:03d}")) for i, e in enumerate(episodes)]
    if len(set(names)) != len(names):
        raise ValueError(f"{root}: episode names repeat ({names}); expected one name each")
    raw = {f"raw/{n}_retargeted.npz": Trajectory(e.actions, fps, meta={"name": n})
           for n, e in zip(names, episodes)}
    reference = None
    if preprocess:
        from dexjax.sim.demos import preprocess as run_preprocess

        acts, objs, _, al = run_preprocess([t for t in raw.values()],
                                           [e.object_pose for e in episodes], cfg)
        reference = names[al.reference]
        log(f"resampled to {cfg.fps:g} fps, filtered and aligned to {reference}")
    elif not math.isclose(fps, cfg.fps):
        raise ValueError(f"{root}: fps is {fps:g}; expected the control rate {cfg.fps:g} for "
                         "processed demos (pass --preprocess to resample, filter and align)")
    else:
        acts = [e.actions for e in episodes]
        objs = [e.object_pose for e in episodes]
    env_cfg = cfg.demonstrator.env
    env = CEnv(env_cfg)
    records, states = [], []
    for i, name in enumerate(names):
        if not preprocess:  # the dataset's own arrays, before they are replayed
            check_demo(Demo(acts[i], episodes[i].state, objs[i], fps, meta={"name": name}), fps)
        v = _validate(env, acts[i], objs[i], cfg.validate_tol)
        replayed = v.pop("robot_state")
        states.append(replayed if preprocess else episodes[i].state)
        records.append({"name": name, "file": f"{name}.npz", "raw": None,
                        "retargeted": f"raw/{name}_retargeted.npz", **v, "frames": len(acts[i]),
                        "raw_frames": episodes[i].length, "seed": None, "dtw_cost": None,
                        "max_fingertip_residual": None})
    ok = [i for i, r in enumerate(records) if r["passed"]]
    if not ok:
        raise ValueError(f"{root}: no episode passed validation; see the reasons: "
                         + "; ".join(f"{r['name']}: {r['reason']}" for r in records))
    goal = np.mean([objs[i][-1, :3] for i in ok], axis=0)
    start = mean_start_action(np.stack([acts[i][0] for i in ok]))
    files: dict[str, Any] = dict(raw)
    for i, r in enumerate(records):
        r["final_dist_goal"] = float(np.linalg.norm(np.asarray(r["replay_final_pos"]) - goal))
        r["success"] = bool(r["passed"] and r["final_dist_goal"] < env_cfg.success_threshold)
        demo = Demo(actions=acts[i], robot_state=states[i], object_pose=objs[i], fps=cfg.fps,
                    meta={k: r[k] for k in ("name", "seed", "passed", "reason", "replay_error",
                                            "final_dist_goal")})
        check_demo(demo, cfg.fps)
        files[r["file"]] = demo
    episode_len = max(env_cfg.episode_len, math.ceil(1.1 * max(len(a) for a in acts)))
    task = dataclasses.replace(env_cfg, goal_pos=tuple(float(x) for x in goal),
                               start_action=tuple(float(x) for x in start),
                               episode_len=episode_len)
    index = {
        "version": 1, "fps": cfg.fps, "num_demos": len(records), "num_passed": len(ok),
        "num_success": sum(r["success"] for r in records),
        "passed": [records[i]["name"] for i in ok],
        "failed": [{"name": r["name"], "reason": r["reason"]} for r in records if not r["passed"]],
        "goal": goal.tolist(), "start_action": start.tolist(), "reference": reference,
        "config": to_dict(cfg), "task": to_dict(task), "demos": records,
        "source": {"lerobot": str(root), "fps": fps, "robot_type": info.get("robot_type"),
                   "preprocessed": preprocess},
    }
    write_dataset(out_dir, files, index)
    for r in records:
        if not r["passed"]:
            log(f"FAILED validation: {r['name']}: {r['reason']} (excluded)")
    log(f"{len(ok)} of {len(records)} episodes passed validation")
    return index
