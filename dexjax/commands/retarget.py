"""`dexjax retarget KEYPOINTS... --out FILE`: human keypoints -> robot trajectories.

Inputs: ``.npy`` arrays [T, 21, 3] (metres, MANO order; ``--frame wrist`` when already in the
hand's own frame, ``--frame world`` when in a world or camera frame: then the wrist position is
keypoint 0 and the hand's axes come from the palm keypoints), HandMotion ``.npz`` files
(dexjax.data.containers), or folders of either. All inputs form one batch, cut into chunks of
``--chunk`` sequences that share one compiled program.

Output layout (one ``.npz``): with one input, the Trajectory written by
``dexjax.data.containers.save`` (so ``load(FILE)`` returns it) plus the top-level keys
``actions`` [T, 25], ``fingertip_residual`` [T, 5] metres, ``converged`` [T, 5] bool,
``nan_frames`` [T] bool. With several inputs, FILE is a folder's worth of files in one: the keys
are prefixed ``<i>/`` (i = input index: ``0/actions``, ...), and ``names`` [B] lists the inputs;
``--out`` ending in a folder (no .npz suffix) writes one Trajectory file per input instead.
``read_output(FILE)`` reads either .npz layout back as a list of Trajectories (the top-level
copies make ``dexjax.data.containers.load`` refuse the file as it stands).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dexjax.commands import add_config_flags, output_file, output_folder
from dexjax.configs import dataclass_from_args
from dexjax.data.containers import HandMotion, Trajectory, load, save
from dexjax.retarget.config import RetargetConfig


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "retarget",
        help="retarget human hand keypoints to robot actions",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("keypoints", nargs="+", help=".npy [T,21,3] / HandMotion .npz / folders")
    p.add_argument("--out", required=True, type=output_path,
                   help="output .npz (or a folder: one file per input)")
    p.add_argument(
        "--frame",
        choices=("wrist", "world"),
        default="wrist",
        help="frame of .npy keypoints (HandMotion files carry their own)",
    )
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of .npy inputs")
    p.add_argument("--chunk", type=int, default=64, help="sequences per compiled batch")
    p.add_argument("--plot", default=None, type=output_file,
                   help="optional PNG strip of the first input")
    add_config_flags(p, RetargetConfig, prefix="cfg.")
    p.set_defaults(func=run)


def output_path(text: str) -> str:
    """argparse type of --out: a .npz file, or else a folder (the module docstring's layout)."""
    return output_file(text) if Path(text).suffix == ".npz" else output_folder(text)


def _expand(paths: list[str]) -> list[Path]:
    out = []
    for s in paths:
        path = Path(s)
        if path.is_dir():
            found = sorted([*path.glob("*.npy"), *path.glob("*.npz")])
            if not found:
                raise ValueError(f"{path}: folder holds no .npy or .npz file")
            out.extend(found)
        elif path.suffix in (".npy", ".npz") and path.exists():
            out.append(path)
        else:
            raise ValueError(f"{path}: not an existing .npy/.npz file or folder")
    return out


def load_motion(path: Path, frame: str, fps: float) -> HandMotion:
    """One input file -> HandMotion (module docstring)."""
    if path.suffix == ".npz":
        return load(path, expect=HandMotion)
    kp = np.load(path, allow_pickle=False)
    if kp.ndim != 3 or kp.shape[1:] != (21, 3):
        raise ValueError(f"{path}: keypoints have shape {kp.shape}; expected [T, 21, 3] metres")
    meta = {"name": path.stem, "file": str(path), "frame": frame}
    if frame == "wrist":
        return HandMotion.from_wrist_frame_keypoints(kp, fps, meta=meta)
    t = kp.shape[0]
    return HandMotion(
        kp - kp[:, :1], kp[:, 0].copy(), np.tile([1.0, 0.0, 0.0, 0.0], (t, 1)), fps, meta=meta
    )


def _summary(trajs: list[Trajectory]) -> dict:
    res = np.concatenate([t.extras["fingertip_residual"] for t in trajs])
    conv = np.concatenate([t.extras["converged"] for t in trajs])
    nan = np.concatenate([t.extras["nan_frames"] for t in trajs])
    return {
        "sequences": len(trajs),
        "frames": int(res.shape[0]),
        "nan_frames": int(nan.sum()),
        "median_fingertip_residual_mm": float(1e3 * np.median(res)),
        "p95_fingertip_residual_mm": float(1e3 * np.percentile(res, 95)),
        "converged_share": float(conv.mean()),
    }


def _arrays(traj: Trajectory) -> dict[str, np.ndarray]:
    return {"actions": traj.actions, **{k: np.asarray(v) for k, v in traj.extras.items()}}


def write_output(out: Path, trajs: list[Trajectory], names: list[str]) -> list[Path]:
    """Write the trajectories per the module docstring's layout. Returns the files written."""
    if out.suffix != ".npz":
        return [save(out / f"{n}.npz", t) for n, t in zip(names, trajs)]
    if len(trajs) == 1:
        save(out, trajs[0])
        with np.load(out, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays.update(_arrays(trajs[0]))
    else:
        arrays = {f"{i}/{k}": v for i, t in enumerate(trajs) for k, v in _arrays(t).items()}
        arrays["names"] = np.asarray(names)
        arrays["meta"] = np.asarray(json.dumps([t.meta for t in trajs]))
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as fh:
        np.savez(fh, **arrays)
    return [out]


def read_output(path: str | Path) -> list[Trajectory]:
    """The Trajectories of a FILE written by ``write_output`` (.npz layouts above)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    if "names" not in arrays:
        meta = json.loads(str(arrays["__meta__"]))
        extras = {k: arrays[f"extras/{k}"] for k in meta["extras"]}
        return [Trajectory(arrays["actions"], meta["fps"], meta["meta"], extras)]
    metas = json.loads(str(arrays["meta"]))
    out = []
    for i, meta in enumerate(metas):
        extras = {
            k.split("/", 1)[1]: v
            for k, v in arrays.items()
            if k.startswith(f"{i}/") and k != f"{i}/actions"
        }
        fps = meta["input_fps"]
        out.append(Trajectory(arrays[f"{i}/actions"], fps, meta, extras))
    return out


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dexjax.hand.kinematics import load_hand
    from dexjax.retarget.pipeline import retarget_batch

    cfg = dataclass_from_args(RetargetConfig(), args, prefix="cfg.")
    if args.chunk < 1:
        raise ValueError(f"--chunk is {args.chunk}; expected >= 1")
    paths = _expand(args.keypoints)
    motions = [load_motion(p, args.frame, args.fps) for p in paths]
    hand = load_hand()
    chunk = min(args.chunk, len(motions))
    trajs: list[Trajectory] = []
    with tqdm(total=sum(m.num_frames for m in motions), unit="frame", file=sys.stderr) as bar:
        for i in range(0, len(motions), chunk):
            part = motions[i : i + chunk]
            trajs.extend(retarget_batch(part, cfg, hand, batch_size=chunk))
            bar.update(sum(m.num_frames for m in part))
    names = [p.stem for p in paths]
    written = write_output(Path(args.out), trajs, names)
    if args.plot:
        from dexjax.retarget.plots import plot_retarget_strip

        plot_retarget_strip(motions[0], trajs[0], args.plot, cfg=cfg, hand=hand)
    s = _summary(trajs)
    print(
        f"retargeted {s['frames']} frames in {s['sequences']} sequence(s) "
        f"({s['nan_frames']} NaN frames bridged): fingertip residual median "
        f"{s['median_fingertip_residual_mm']:.3f} mm, p95 {s['p95_fingertip_residual_mm']:.2f} mm;"
        f" converged {100 * s['converged_share']:.1f}%; wrote {', '.join(map(str, written))}"
    )
    return 0
