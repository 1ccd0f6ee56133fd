"""`dexjax export lerobot` and `dexjax import lerobot`: LeRobotDataset v3.0 out and in.

    dexjax export lerobot --demos results/quickstart/demos --out DIR     # the validated demos
    dexjax export lerobot --rollouts results/quickstart/eval --out DIR   # kept evaluation episodes
    dexjax import lerobot DIR --out DEMOS [--preprocess]                 # a dexjax demos folder

The dataset's layout and its units are in dexjax.lerobot. The export renders the episodes
as videos/observation.images.<camera>/ where an offscreen renderer runs (else it says so in one
line and writes the numbers alone; --no-video skips it).
"""

from __future__ import annotations

import argparse
import sys

from dexjax.commands import existing_path, output_folder


def register(subparsers) -> None:
    exp = subparsers.add_parser("export", help="write demos or evaluation episodes in another "
                                "format (LeRobotDataset v3.0)")
    fmt = exp.add_subparsers(dest="export_format", required=True)
    p = fmt.add_parser("lerobot", help="a LeRobotDataset v3.0 folder",
                       description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--demos", type=existing_path, help="a demos folder (`dexjax demos make`): "
                     "the demos that passed validation")
    src.add_argument("--rollouts", type=existing_path, help="a results folder of evaluations "
                     "whose episodes were kept (rollouts/*.npz: `dexjax evaluate "
                     "--keep-rollouts N`), replayed for their states")
    p.add_argument("--out", required=True, type=output_folder, help="the dataset folder")
    p.add_argument("--no-video", action="store_true", help="write no video")
    p.add_argument("--camera", default="front", help="the scene camera of the video "
                   "(default: front)")
    p.set_defaults(func=export_lerobot)

    imp = subparsers.add_parser("import", help="read demos of another format (LeRobotDataset "
                                "v3.0) as a dexjax demos folder")
    fmt = imp.add_subparsers(dest="import_format", required=True)
    p = fmt.add_parser("lerobot", help="a LeRobotDataset v3.0 of a hand of dexjax's layout",
                       description="Reads observation.state [25], observation.object_pose [7] "
                       "and action [25] (dexjax.lerobot), checks and validates the "
                       "episodes as `dexjax demos make` does, and writes a demos folder.")
    p.add_argument("dir", type=existing_path, help="the LeRobot dataset folder")
    p.add_argument("--out", required=True, type=output_folder, help="the demos folder to write")
    p.add_argument("--preprocess", action="store_true",
                   help="resample to the control rate, filter and DTW-align first (raw "
                        "recordings); default: the episodes are processed demos at 30 fps")
    p.set_defaults(func=import_lerobot)


def export_lerobot(args: argparse.Namespace) -> int:
    from dexjax.analysis.video import VideoConfig, video_unavailable
    from dexjax.lerobot.export import demo_episodes, rollout_episodes, write_lerobot

    if args.demos is not None:
        episodes, fps, env_cfg = demo_episodes(args.demos)
    else:
        episodes, fps, env_cfg = rollout_episodes(args.rollouts)
    video = None if args.no_video else VideoConfig(camera=args.camera)
    reason = None if video is None else video_unavailable(video)
    if reason is not None:
        print(f"dexjax export: no video: {reason}", file=sys.stderr)
        video = None
    path = write_lerobot(args.out, episodes, fps, env_cfg, video)
    frames = sum(e.length for e in episodes)
    print(f"wrote {path.parent.parent}: {len(episodes)} episodes, {frames} frames at {fps:g} fps"
          + ("" if video is None else f", video observation.images.{video.camera}"))
    return 0


def import_lerobot(args: argparse.Namespace) -> int:
    from dexjax.commands.demos import _print_table
    from dexjax.lerobot.load import import_lerobot as run

    index = run(args.dir, args.out, preprocess=args.preprocess)
    _print_table(index)
    return 0
