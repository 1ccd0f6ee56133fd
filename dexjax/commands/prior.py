"""`dexjax prior build|show`: build the cached motion prior, or print a built prior's report."""

from __future__ import annotations

import json
from pathlib import Path

from dexjax.commands import add_config_flags, existing_path, output_folder
from dexjax.configs import dataclass_from_args


def register(subparsers) -> None:
    from dexjax.retarget.prior import PriorBuildConfig

    parser = subparsers.add_parser("prior", help="build or inspect the motion prior")
    sub = parser.add_subparsers(dest="prior_command", required=True)
    build = sub.add_parser("build", help="sources -> 30 fps -> retarget -> prior.npz + prior.json")
    build.add_argument("--out", required=True, type=output_folder, help="output folder")
    build.add_argument("--demos", default="", metavar="DIR", type=existing_path,
                       help="a demos folder (`dexjax demos make`): prior.json's coverage then "
                            "also holds the nearest-prior-frame distances of its passed demos' "
                            "frames (16 hand joints, rad) (default: none)")
    add_config_flags(build, PriorBuildConfig)
    build.set_defaults(func=_build)
    show = sub.add_parser("show", help="print the report of a built prior")
    show.add_argument("dir", type=existing_path, help="a prior folder (`dexjax prior build`)")
    show.set_defaults(func=_show)


def _build(args) -> int:
    from dexjax.retarget.prior import PriorBuildConfig, build_prior

    cfg = dataclass_from_args(PriorBuildConfig(), args)
    demo_joints = _demo_joints(args.demos) if args.demos else None  # before the long build
    report = build_prior(cfg, args.out, demo_joints=demo_joints)
    keys = ("sequences", "frames", "train_sequences", "val_sequences", "nan_frames",
            "sequences_shorter_than_N", "runs_shorter_than_N", "ik_nonconverged_frames",
            "build_seconds")
    summary = {k: report[k] for k in keys}
    cov = report["coverage"]
    summary["coverage"] = {k: cov[k] for k in ("prior_nn_rad_median", "prior_nn_rad_p95",
                                               "demo_nn_rad_median", "demo_nn_rad_p95", "ratio",
                                               "meets_goal", "queries", "reference_frames")
                           if k in cov}
    print(json.dumps(summary, indent=2))
    print(f"wrote {Path(args.out) / 'prior.npz'} and prior.json")
    return 0


def _demo_joints(directory: str):
    """[T, 16] hand joint angles (rad): actions[:, HAND] of the passed demos in ``directory``,
    concatenated. ValueError naming the folder when none passed validation."""
    import numpy as np

    from dexjax.sim.demos import load_demos
    from dexjax.spaces import HAND

    demos, _ = load_demos(directory)
    if not demos:
        raise ValueError(f"{directory}: no demo passed validation; nothing to measure the "
                         "coverage of (see `dexjax demos show`)")
    return np.concatenate([np.asarray(d.actions)[:, HAND] for d in demos]).astype(np.float32)


def _show(args) -> int:
    from dexjax.data.windows import load_prior

    ds = load_prior(args.dir)
    info = {k: v for k, v in ds.info.items() if k != "config"}
    print(json.dumps(info, indent=2))
    print(f"frames {ds.frames.shape}, sequences {ds.num_sequences}")
    return 0
