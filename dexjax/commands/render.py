"""`dexjax render`: a PNG of the pick-and-place scene with the hand in a given pose."""

from __future__ import annotations

import argparse
import sys

from dexjax.commands import add_config_flags, output_file
from dexjax.configs import dataclass_from_args


def register(sub: argparse._SubParsersAction) -> None:
    from dexjax.sim.render import RenderConfig

    p = sub.add_parser(
        "render",
        help="write a PNG of the scene with the hand in a pose",
        description=__doc__ + " --pose grasp (the scripted grasp, simulated, cube lifted), open "
        "(its start pose) or a .npy of a 25-D action / [T, 25] actions. Offscreen: MUJOCO_GL=egl "
        "on a GPU machine, osmesa (libosmesa6) on a CPU machine; chosen here when unset.",
    )
    p.add_argument("--out", default="render.png", type=output_file,
                   help="PNG file to write (default: render.png)")
    add_config_flags(p, RenderConfig)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dexjax.sim import render
    from dexjax.sim.render import RenderConfig, RenderUnavailable

    try:
        cfg = dataclass_from_args(RenderConfig(), args)
        path = render.render_pose(cfg, args.out)
    except RenderUnavailable as e:
        print(f"dexjax render: cannot render on this machine: {e}", file=sys.stderr)
        return 3
    except (ValueError, OSError) as e:
        print(f"dexjax render: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({cfg.width}x{cfg.height}, pose {cfg.pose}, camera {cfg.camera})")
    return 0
