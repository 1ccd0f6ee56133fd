"""A LeRobotDataset v3.0 folder of our layout read back, checked feature by feature, and
imported as a validated dexjax demos folder (dexjax.lerobot)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dexjax import schema as S
from dexjax.configs import to_dict
from dexjax.data.containers import Demo, Trajectory
from dexjax.data.preprocess import mean_start_action
from dexjax.data.preprocess import preprocess as run_preprocess
from dexjax.lerobot.layout import CODEBASE_VERSION, INFO_PATH, VECTORS, Episode, require_pyarrow
from dexjax.sim.cenv import CEnv
from dexjax.sim.demos import DemosConfig, check_demo, write_dataset
from dexjax.spaces import OBJ_POS, OBJ_QUAT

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
    pa, pq = require_pyarrow()
    root = Path(root)
    if not (root / INFO_PATH).is_file():
        raise ValueError(f"{root}: no {INFO_PATH}; expected a LeRobot v3.0 dataset folder")
    try:
        info = json.loads((root / INFO_PATH).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{root / INFO_PATH} is not valid JSON: {e}") from None
    if not isinstance(info, dict):  # bad file content: a ValueError, as every refusal here
        what = f"{root / INFO_PATH} holds a JSON {type(info).__name__}"
        raise ValueError(f"{what}; expected an object (LeRobot's info.json)")  # noqa: TRY004
    check_layout(info, root)
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < math.inf:
        raise ValueError(f"{root / INFO_PATH}: fps is {fps!r}; expected a number of frames per "
                         "second > 0")
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{root}: no data/*/*.parquet files")
    cols = ["index", "episode_index", *VECTORS]
    for f in files:
        missing = [c for c in cols if c not in pq.read_schema(f).names]
        if missing:
            raise ValueError(f"{f}: no column {', '.join(map(repr, missing))}; expected the "
                             f"columns {cols}")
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
        zero = np.flatnonzero(np.linalg.norm(o[:, OBJ_QUAT], axis=1) < 1e-6)
        if len(zero):  # no orientation at all: a replay or a policy would read garbage
            raise ValueError(f"{root}: episode {meta.get('name')!r} has an all-zero object "
                             f"quaternion at {len(zero)} of {len(o)} frames (first "
                             f"{zero[:5].tolist()}); expected unit quaternions (w, x, y, z)")
        episodes.append(Episode(a, vec["observation.state"][rows].astype(float), o, meta,
                                (o[0, OBJ_POS], a[0], 0)))
    return episodes, float(info["fps"]), info


def _episode_metas(root: Path) -> dict[int, dict]:
    """episode_index -> its ``dexjax/*`` columns (prefix dropped) from meta/episodes/*."""
    _, pq = require_pyarrow()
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


def check_episode_name(name: str, root: str | Path = "") -> None:
    """Raise ValueError naming ``name`` unless it is one plain path component (no folder
    separator, not "", "." or "..", no NUL): an episode's name becomes the file
    ``<out>/<name>.npz``, and a dataset's names must never write outside ``--out``."""
    plain = (name not in ("", ".", "..") and "/" not in name and "\\" not in name
             and "\0" not in name and Path(name).name == name)
    if not plain:
        where = f"{root}: " if root else ""
        raise ValueError(f"{where}episode name {name!r} is not a plain file name; expected one "
                         "path component without '/', '\\' or '..' (it names <out>/<name>.npz)")


def _validate(env, actions: np.ndarray, object_pose: np.ndarray, tol: float) -> dict:
    """The validation of dexjax.sim.demos.make_demos: replay ``actions`` open loop from the first
    action with the cube at its recorded start; passed when the physics stays finite, the cube
    is lifted and its final position is within ``tol`` m of the recorded final position.
    Returns the record fields and ``robot_state`` [T, 25] measured in the replay."""
    robot, _, met = env.replay(actions, cube_pos=object_pose[0, OBJ_POS], start=actions[0])
    final = env.measure()[1][OBJ_POS]
    err = float(np.linalg.norm(final - object_pose[-1, OBJ_POS]))
    reasons = []
    if met[S.NAN]:
        reasons.append("NaN in the physics")
    if not met[S.LIFTED]:
        reasons.append("cube not lifted")
    if err >= tol:
        reasons.append(f"final object position {err * 1000:.0f} mm from the recorded one "
                       f"(tolerance {tol * 1000:.0f} mm)")
    return {"passed": not reasons, "reason": "; ".join(reasons),
            "recorded_final_pos": object_pose[-1, :3].tolist(), "replay_final_pos": final.tolist(),
            "replay_error": err, "lifted": bool(met[S.LIFTED]), "nan": bool(met[S.NAN]),
            "robot_state": robot}


def import_lerobot(root: str | Path, out_dir: str | Path, preprocess: bool = False,
                   cfg: Any = None, log: Callable[[str], None] = print) -> dict:
    """A LeRobot v3.0 dataset of our layout -> a dexjax demos folder (dexjax.sim.demos layout),
    through ``dexjax demos``' checks and validation; ``dexjax demos show`` and training read it.

    Without ``preprocess`` the episodes are taken as processed demos (as dexjax exports them):
    the dataset's fps must be the control rate, and robot_state is the dataset's
    observation.state. With ``preprocess`` they are first resampled to the control rate,
    filtered and DTW-aligned (dexjax.data.preprocess), and robot_state is measured in the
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

    cfg = DemosConfig() if cfg is None else cfg
    episodes, fps, info = read_lerobot(root)
    names = [str(e.meta.get("name", f"episode_{i:03d}")) for i, e in enumerate(episodes)]
    for name in names:
        check_episode_name(name, root)
    if len(set(names)) != len(names):
        raise ValueError(f"{root}: episode names repeat ({names}); expected one name each")
    raw = {f"raw/{n}_retargeted.npz": Trajectory(e.actions, fps, meta={"name": n})
           for n, e in zip(names, episodes)}
    reference = None
    if preprocess:

        acts, objs, _, al = run_preprocess([t for t in raw.values()],
                                           [e.object_pose for e in episodes], cfg.preprocessing)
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
    goal = np.mean([objs[i][-1, OBJ_POS] for i in ok], axis=0)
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

