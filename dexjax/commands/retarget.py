"""`dexjax retarget KEYPOINTS... --out FILE`: human keypoints -> robot trajectories.

Inputs: ``.npy`` arrays [T, 21, 3] (metres, MANO order; ``--frame wrist`` when already in the
hand's own frame, ``--frame world`` when in a world or camera frame: then the wrist position is
keypoint 0 and the hand's axes come from the palm keypoints), HandMotion ``.npz`` files
(dexjax.data.containers), or folders of either. All inputs form one batch, cut into chunks of
``--chunk`` sequences that share one compiled program.

Names: each input is named by its path relative to the inputs' common folder, without the suffix
(``in/A/seq.npy`` and ``in/B/seq.npy`` are ``A/seq`` and ``B/seq``; a single input is its stem).
Before any work the command refuses two inputs of one name and an output that would overwrite an
input. An input that cannot be read or retargeted (bad shape, corrupt file, no valid frame, wrong
units) is reported with its reason while the others are written; the exit status is then 1.

Output layout (one ``.npz``): with one input, the Trajectory written by
``dexjax.data.containers.save`` (so ``load(FILE)`` returns it) plus the top-level keys
``actions`` [T, 25], ``fingertip_residual`` [T, 5] metres, ``converged`` [T, 5] bool,
``nan_frames`` [T] bool, ``bridge_affected`` [T] bool (frames whose solution depends on the
bridged NaN frames: dexjax.retarget.pipeline.bridge_affected). With several inputs, FILE is a
folder's worth of files in one: the keys are prefixed ``<i>/`` (i = input index: ``0/actions``,
...), and ``names`` [B] lists the inputs' names; ``--out`` ending in a folder (no .npz suffix)
writes one Trajectory file per input instead, ``<out>/<name>.npz``. ``read_output(FILE)`` reads
either .npz layout back as a list of Trajectories (the top-level copies make
``dexjax.data.containers.load`` refuse the file as it stands).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from dexjax.commands import add_config_flags, output_file, output_folder
from dexjax.configs import UsageError, dataclass_from_args
from dexjax.data.containers import HandMotion, Trajectory, load, load_npy, save
from dexjax.results import atomic_open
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


def _expand(paths: list[str]) -> tuple[list[Path], dict[Path, str]]:
    """Input arguments -> (the .npy/.npz files they name, {bad argument: reason})."""
    files, bad = [], {}
    for s in paths:
        path = Path(s)
        if path.is_dir():
            found = sorted([*path.glob("*.npy"), *path.glob("*.npz")])
            files.extend(found)
            if not found:
                bad[path] = "folder holds no .npy or .npz file"
        elif path.suffix in (".npy", ".npz") and path.is_file():
            files.append(path)
        else:
            bad[path] = "not an existing .npy/.npz file or folder"
    return files, bad


def input_names(paths: list[Path]) -> list[str]:
    """Each path relative to the paths' common folder, without its suffix (module docstring).

    Raises:
        UsageError: naming the inputs when two of them get one name.
    """
    if not paths:
        return []
    full = [Path(os.path.abspath(p)) for p in paths]
    root = os.path.commonpath([p.parent for p in full])
    names = [p.relative_to(root).with_suffix("").as_posix() for p in full]
    seen: dict[str, Path] = {}
    for name, path in zip(names, paths):
        if name in seen:
            raise UsageError(
                f"inputs {seen[name]} and {path} both get the name {name!r}; expected one input "
                "per name (rename one, or retarget them in separate runs)"
            )
        seen[name] = path
    return names


def output_paths(out: Path, names: list[str]) -> list[Path]:
    """The files ``write_output`` writes for these input names (module docstring)."""
    return [out] if out.suffix == ".npz" else [out / f"{n}.npz" for n in names]


def check_no_overwrite(inputs: list[Path], outputs: list[Path]) -> None:
    """Raises UsageError naming the input when an output file is one of the inputs."""
    given = {p.resolve(): p for p in inputs}
    for out in outputs:
        if out.resolve() in given:
            raise UsageError(
                f"{out} would overwrite the input {given[out.resolve()]}; expected output "
                "paths (--out, --plot) that are none of the inputs"
            )


def load_motion(path: Path, frame: str, fps: float) -> HandMotion:
    """One input file -> HandMotion (module docstring)."""
    if path.suffix == ".npz":
        return load(path, expect=HandMotion)
    kp = load_npy(path)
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
    def total(key):
        return np.concatenate([t.extras[key] for t in trajs])

    res = total("fingertip_residual")
    return {
        "sequences": len(trajs),
        "frames": int(res.shape[0]),
        "nan_frames": int(total("nan_frames").sum()),
        "bridge_affected_frames": int(total("bridge_affected").sum()),
        "median_fingertip_residual_mm": float(1e3 * np.median(res)),
        "p95_fingertip_residual_mm": float(1e3 * np.percentile(res, 95)),
        "converged_share": float(total("converged").mean()),
    }


def _arrays(traj: Trajectory) -> dict[str, np.ndarray]:
    return {"actions": traj.actions, **{k: np.asarray(v) for k, v in traj.extras.items()}}


def write_output(out: Path, trajs: list[Trajectory], names: list[str]) -> list[Path]:
    """Write the trajectories per the module docstring's layout. Returns the files written."""
    if out.suffix != ".npz":
        return [save(path, t) for path, t in zip(output_paths(out, names), trajs)]
    if len(trajs) == 1:
        save(out, trajs[0])
        with np.load(out, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays.update(_arrays(trajs[0]))
    else:
        arrays = {f"{i}/{k}": v for i, t in enumerate(trajs) for k, v in _arrays(t).items()}
        arrays["names"] = np.asarray(names)
        arrays["meta"] = np.asarray(json.dumps([t.meta for t in trajs]))
    with atomic_open(out, "wb") as fh:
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


def _load_checked(path: Path, frame: str, fps: float, cfg: RetargetConfig) -> HandMotion:
    """One input read and checked as the retargeter will (prepare_motion raises on bad input)."""
    from dexjax.retarget.pipeline import prepare_motion

    motion = load_motion(path, frame, fps)
    prepare_motion(motion, cfg)
    return motion


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dexjax.hand.kinematics import load_hand
    from dexjax.retarget.pipeline import retarget_batch

    cfg = dataclass_from_args(RetargetConfig(), args, prefix="cfg.")
    if args.chunk < 1:
        raise ValueError(f"--chunk is {args.chunk}; expected >= 1")
    paths, failed = _expand(args.keypoints)
    names = input_names(paths)
    out = Path(args.out)
    plot = [Path(args.plot)] if args.plot else []
    check_no_overwrite(paths, [*output_paths(out, names), *plot])
    motions, kept = [], []
    for path, name in zip(paths, names):
        try:
            motions.append(_load_checked(path, args.frame, args.fps, cfg))
            kept.append(name)
        except Exception as e:  # noqa: BLE001 - any bad file is reported and skipped
            failed[path] = f"{type(e).__name__}: {str(e).removeprefix(f'{path}: ')}"
    for path, reason in failed.items():
        print(f"retarget: skipped {path}: {reason}", file=sys.stderr)
    if not motions:
        print(f"retarget: none of the {len(failed)} inputs could be retargeted", file=sys.stderr)
        return 1
    hand = load_hand()
    chunk = min(args.chunk, len(motions))
    trajs: list[Trajectory] = []
    with tqdm(total=sum(m.num_frames for m in motions), unit="frame", file=sys.stderr) as bar:
        for i in range(0, len(motions), chunk):
            part = motions[i : i + chunk]
            trajs.extend(retarget_batch(part, cfg, hand, batch_size=chunk))
            bar.update(sum(m.num_frames for m in part))
    written = write_output(out, trajs, kept)
    if args.plot:
        from dexjax.retarget.plots import plot_retarget_strip

        plot_retarget_strip(motions[0], trajs[0], args.plot, cfg=cfg, hand=hand)
    s = _summary(trajs)
    print(
        f"retargeted {s['frames']} frames in {s['sequences']} sequence(s) "
        f"({s['nan_frames']} NaN frames bridged, {s['bridge_affected_frames']} frames flagged "
        f"bridge_affected): fingertip residual median "
        f"{s['median_fingertip_residual_mm']:.3f} mm, p95 {s['p95_fingertip_residual_mm']:.2f} mm;"
        f" converged {100 * s['converged_share']:.1f}%; wrote {', '.join(map(str, written))}"
        + (f"; {len(failed)} input(s) skipped (listed above)" if failed else "")
    )
    return 1 if failed else 0
