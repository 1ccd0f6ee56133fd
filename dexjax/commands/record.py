"""`dexjax record`: a tag video + glove stream -> a HandMotion file for `dexjax retarget`.

    dexjax record --video V.avi --glove G.jsonl --camera C.yaml [--tags T.json] --out M.npz
    dexjax record --listen-glove G.jsonl [--port 14043] [--seconds 60]   (record the glove)
    dexjax record --make-synthetic DIR [--frames 100]   (a synthetic recording with ground truth)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dexjax.commands import (
    add_config_flags,
    existing_path,
    output_file,
    output_folder,
    positive_float,
)
from dexjax.configs import UsageError, dataclass_from_args


def register(subparsers) -> None:
    from dexjax.acquisition.record import RecordConfig

    p = subparsers.add_parser("record", help="recorded video + glove stream -> HandMotion file",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--video", type=existing_path,
                   help="video file or folder of images with the tags")
    p.add_argument("--glove", type=existing_path,
                   help="glove recording (.jsonl from --listen-glove)")
    p.add_argument("--camera", type=existing_path,
                   help="camera calibration (OpenCV YAML/XML or JSON)")
    p.add_argument("--tags", type=existing_path,
                   help="tag layout JSON (TagLayout); default: the built-in layout")
    p.add_argument("--video-fps", type=positive_float, default=None,
                   help="override the video's fps")
    p.add_argument("--out", type=output_file, help="output HandMotion .npz")
    p.add_argument("--listen-glove", metavar="JSONL", type=output_file,
                   help="record the Rokoko UDP stream to JSONL")
    p.add_argument("--port", type=int, default=14043, help="UDP port for --listen-glove")
    p.add_argument("--host", default="127.0.0.1", help="address to bind for --listen-glove")
    p.add_argument("--seconds", type=positive_float, default=60.0,
                   help="duration of --listen-glove")
    p.add_argument("--overwrite", action="store_true",
                   help="let --listen-glove replace an existing file (default: refused)")
    p.add_argument("--make-synthetic", metavar="DIR", type=output_folder,
                   help="write a synthetic recording to DIR")
    p.add_argument("--frames", type=int, default=100, help="frames of --make-synthetic")
    add_config_flags(p, RecordConfig)
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.make_synthetic:
        return _synthetic(args)
    if args.listen_glove:
        return _listen(args)
    missing = [f"--{k}" for k in ("video", "camera", "out") if not getattr(args, k)]
    if missing:
        raise UsageError(f"{', '.join(missing)} required (or --listen-glove / --make-synthetic; "
                         "see `dexjax record --help`)")
    from dexjax.acquisition import geometry as geo
    from dexjax.acquisition.record import RecordConfig, record
    from dexjax.data.containers import save

    cfg = dataclass_from_args(RecordConfig(), args)
    layout = geo.load_layout(args.tags) if args.tags else geo.TagLayout()
    motion, track = record(args.video, args.glove, args.camera, layout, cfg, args.video_fps)
    save(args.out, motion)
    print(json.dumps(motion.meta, indent=2))
    print(f"wrote {args.out}: {motion.num_frames} frames at {motion.fps:g} fps")
    return 0


def _listen(args) -> int:
    from dexjax.acquisition import glove_packet as gp
    from dexjax.acquisition import glove_stream as gs

    if Path(args.listen_glove).exists() and not args.overwrite:
        raise UsageError(f"--listen-glove {args.listen_glove}: the file exists; expected a new "
                         "file (or --overwrite to replace that recording)")
    cfg = gp.GloveConfig(host=args.host, port=args.port)
    try:
        gs.check_host(args.host, args.port)
    except ValueError as e:
        raise UsageError(f"--host: {e}") from None
    print(f"listening on {args.host}:{args.port} for {args.seconds:g} s ...")
    try:
        stats, code = gs.record_udp(args.listen_glove, cfg, duration_s=args.seconds), 0
    except gs.RecordingStopped as stop:  # Ctrl-C: how a user ends a recording
        stats, code = stop.stats, 130
        print("stopped by Ctrl-C", file=sys.stderr)
    print(json.dumps(stats.__dict__))
    if stats.kernel_dropped is None:
        print("datagrams dropped by the kernel (receive buffer full): not reported on this "
              "platform")
    elif stats.kernel_dropped:
        print(f"the kernel dropped {stats.kernel_dropped} datagrams (receive buffer of "
              f"{stats.socket_buffer_bytes} bytes full)", file=sys.stderr)
    print(f"wrote {args.listen_glove}: {stats.accepted} samples")
    return code


def _synthetic(args) -> int:
    from dexjax.acquisition.synthetic import SyntheticConfig, make_recording

    paths = make_recording(Path(args.make_synthetic), SyntheticConfig(num_frames=args.frames))
    for role, path in paths.items():
        print(f"{role}: {path}")
    return 0
