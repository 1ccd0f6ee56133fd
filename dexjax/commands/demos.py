"""`dexjax demos make --out DIR [--num 20 ...]` and `dexjax demos show DIR [--plot [PNG]]
[--video]`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dexjax.commands import add_config_flags, existing_path, output_folder
from dexjax.configs import dataclass_from_args


def register(subparsers) -> None:
    from dexjax.sim.demos import DemosConfig

    p = subparsers.add_parser("demos", help="make or show the task demonstrations")
    sub = p.add_subparsers(dest="demos_command", required=True)
    make = sub.add_parser("make", help="simulate, retarget, preprocess and validate demos")
    make.add_argument("--out", required=True, type=output_folder, help="output folder")
    add_config_flags(make, DemosConfig)
    make.set_defaults(func=_make)
    show = sub.add_parser("show", help="print a dataset's table; --plot writes the figure")
    show.add_argument("dir", type=existing_path, help="a demos folder (`dexjax demos make`)")
    show.add_argument("--plot", nargs="?", const="", default=None, metavar="PNG",
                      help="write the raw vs processed figure (default <dir>/demos.png)")
    show.add_argument("--video", action="store_true",
                      help="write every demo, replayed, as a captioned mp4 to <dir>/videos/")
    show.set_defaults(func=_show)


def _make(args: argparse.Namespace) -> int:
    from dexjax.retarget import retarget_batch
    from dexjax.sim.demos import DemosConfig, make_demos

    cfg = dataclass_from_args(DemosConfig(), args)
    index = make_demos(cfg, args.out, retarget_batch)
    _print_table(index)
    return 0 if index["num_passed"] > 0 else 1


def _print_table(index: dict) -> None:
    from dexjax.sim.demos import summary_rows

    rows = summary_rows(index)
    keys = list(rows[0])
    widths = {k: max(len(k), *(len(str(r[k])) for r in rows)) for k in keys}
    print("  ".join(k.ljust(widths[k]) for k in keys))
    for r in rows:
        print("  ".join(str(r[k]).ljust(widths[k]) for k in keys))
    g = ", ".join(f"{x:.3f}" for x in index["goal"])
    print(f"{index['num_passed']}/{index['num_demos']} passed validation, "
          f"{index['num_success']} within the success threshold of the goal ({g}) m; "
          f"reference {index['reference']}")


def _show(args: argparse.Namespace) -> int:
    from dexjax.sim.demos import plot_demos, read_index

    index = read_index(args.dir)
    missing = [r["file"] for r in index["demos"] if not (Path(args.dir) / r["file"]).is_file()]
    if missing:  # the index's counts would describe files that are not there
        raise ValueError(f"{args.dir}: {len(missing)} of the {len(index['demos'])} demo files "
                         f"its index.json lists are missing ({', '.join(missing[:5])}); expected "
                         "a complete folder (make it again with `dexjax demos make`)")
    _print_table(index)
    if args.plot is not None:
        path = Path(args.plot) if args.plot else Path(args.dir) / "demos.png"
        print(f"figure: {plot_demos(args.dir, path)}")
    if args.video:
        return _videos(Path(args.dir))
    return 0


def _videos(directory: Path) -> int:
    from dexjax.analysis.results import Run
    from dexjax.analysis.rollouts import demo_rollouts
    from dexjax.analysis.video import rollout_videos, video_unavailable

    reason = video_unavailable()
    if reason is not None:
        print(f"dexjax demos show: cannot write videos on this machine: {reason}",
              file=sys.stderr)
        return 3
    for path in rollout_videos(demo_rollouts(Run(directory, ".", {}, {})), directory / "videos"):
        print(f"video: {path}")
    return 0
