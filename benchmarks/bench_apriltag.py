"""Tag detection + pose + filtering speed and accuracy on synthetic 1280x720 frames.

Runs each corner-refinement choice on the same frames (rendered once, optionally through the
MJPG codec) and prints frames/s of detection + pose (+ the causal Kalman filter, per frame) and
the median / p90 pose errors of the moving tags against ground truth, binned by distance.

    python benchmarks/bench_apriltag.py [--frames 60] [--noise 2] [--blur 0.7] [--mjpg]
        [--apriltag-frames 10] [--threads 0] [--repeats 3]

CPU only (OpenCV); the numbers depend on the load of the machine: the load average is printed.
Ends with one JSON line (benchmarks/common.py): ours = frames/s of the default configuration
(dexjax.acquisition.tag_detect.DetectorConfig()), each other configuration a baseline ("none" is
OpenCV's out-of-the-box ArucoDetector: no corner refinement), accuracy per configuration.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import cv2
import numpy as np
from common import print_result

from dexjax.acquisition import camera as cam
from dexjax.acquisition import geometry as geo
from dexjax.acquisition import kalman as kf
from dexjax.acquisition import synthetic as sy
from dexjax.acquisition import tag_detect as td
from dexjax.acquisition import tag_track as tk

_CV_THRESH = dict(thresh_win_min=3, thresh_win_max=23, thresh_win_step=10)  # OpenCV's defaults
METHODS = {
    "subpix+edges (default)": td.DetectorConfig(),
    "subpix+edges, 3 thresh scales": td.DetectorConfig(**_CV_THRESH),
    "subpix tuned (win 5, rel 1.0)": td.DetectorConfig(edge_refine=False),
    "subpix, all OpenCV defaults": td.DetectorConfig(edge_refine=False, subpix_rel_win=0.3,
                                                     subpix_max_iter=30, subpix_eps=0.1,
                                                     **_CV_THRESH),
    "none+edges": td.DetectorConfig(refine="none"),
    "none": td.DetectorConfig(refine="none", edge_refine=False),
    "apriltag": td.DetectorConfig(refine="apriltag", edge_refine=False, **_CV_THRESH),
}


def run_method(name, dcfg, frames, truth, layout, intr, n_frames, repeats) -> dict:
    """Time ``repeats`` passes over the frames (the fastest counts: the machine is shared);
    print one line and return fps, the pose errors (mm, deg) and the missed detections."""
    det = td.Detector(dcfg)
    ids = (layout.wrist_id, layout.object_id)
    t_det = np.inf
    for _ in range(repeats):
        poses = {i: np.full((n_frames, 4, 4), np.nan) for i in ids}
        t0 = time.perf_counter()
        for f in range(n_frames):
            d = det(frames[f])
            for i in ids:
                if i in d:
                    poses[i][f] = tk.tag_pose(d[i], layout.size_of(i), intr)
        t_det = min(t_det, time.perf_counter() - t0)
    # causal filter (the real-time path) on the wrist track, cost per frame
    times = truth.times[:n_frames]
    wrist = poses[layout.wrist_id][:, :3, 3]
    t0 = time.perf_counter()
    if np.isfinite(wrist).all(axis=1).sum() >= 2:
        kf.filter_positions(times, wrist, kf.KalmanConfig(smooth=False, out_fps=None))
    t_filt = time.perf_counter() - t0
    et, er, dist = [], [], []
    for i in ids:
        ok = np.isfinite(poses[i][:, 0, 0])
        ref = truth.cam_tag[i][:n_frames]
        et.append(np.linalg.norm(poses[i][ok, :3, 3] - ref[ok, :3, 3], axis=1))
        er.append(np.degrees(geo.rotation_angle_between(poses[i][ok, :3, :3], ref[ok, :3, :3])))
        dist.append(np.linalg.norm(ref[ok, :3, 3], axis=1))
    et, er, dist = (np.concatenate(x) for x in (et, er, dist))
    missed = 2 * n_frames - et.shape[0]
    near = dist < 0.55
    fps = n_frames / (t_det + t_filt)
    print(f"{name:32s} {fps:7.1f} fps ({1e3 * t_det / n_frames:6.1f} ms det+pose, "
          f"{1e3 * t_filt / n_frames:5.2f} ms filter) | median {1e3 * np.median(et):5.2f} mm "
          f"p90 {1e3 * np.percentile(et, 90):5.2f} mm {np.median(er):5.3f} deg | near/far median "
          f"{1e3 * np.median(et[near]):5.2f}/{1e3 * np.median(et[~near]):5.2f} mm | missed {missed}"
          f" | n={n_frames}")
    return {"fps": fps, "median_mm": 1e3 * np.median(et), "p90_mm": 1e3 * np.percentile(et, 90),
            "median_deg": np.median(er), "near_median_mm": 1e3 * np.median(et[near]),
            "far_median_mm": 1e3 * np.median(et[~near]), "missed": missed, "frames": n_frames}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise, grey levels")
    p.add_argument("--blur", type=float, default=0.7, help="optical blur sigma, pixels")
    p.add_argument("--mjpg", action="store_true", help="pass the frames through the MJPG codec")
    p.add_argument("--apriltag-frames", type=int, default=10,
                   help="frames for the slow CORNER_REFINE_APRILTAG run")
    p.add_argument("--threads", type=int, default=0, help="cv2.setNumThreads (0: OpenCV default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3, help="timed passes; the fastest is shown")
    args = p.parse_args(argv)
    if args.threads:
        cv2.setNumThreads(args.threads)
    cfg = sy.SyntheticConfig(num_frames=args.frames, noise_std=args.noise, blur_sigma=args.blur,
                             seed=args.seed)
    layout = geo.TagLayout()
    truth = sy.ground_truth(cfg, layout)
    frames = list(sy.render_frames(cfg, truth, layout))
    if args.mjpg:
        with tempfile.TemporaryDirectory() as d:
            frames = list(cam.read_video(sy.write_video(os.path.join(d, "v.avi"), frames, cfg.fps)))
    intr = cfg.intrinsics()
    device = (f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads)")
    print(f"device: {device}, load average {os.getloadavg()[0]:.1f}")
    print(f"frames: {args.frames} synthetic {cfg.width}x{cfg.height}, noise {args.noise}, blur "
          f"{args.blur}, mjpg {args.mjpg}; 2 moving 5 cm tags at 0.3-0.8 m + 4 table tags")
    res = {}
    for name, dcfg in METHODS.items():
        n = min(args.apriltag_frames, args.frames) if dcfg.refine == "apriltag" else args.frames
        res[name] = run_method(name, dcfg, frames, truth, layout, intr, n,
                               1 if dcfg.refine == "apriltag" else args.repeats)
    ours = next(iter(METHODS))
    print_result(
        "apriltag",
        res[ours]["fps"],
        {name: r["fps"] for name, r in res.items() if name != ours},
        accuracy={name: {k: v for k, v in r.items() if k != "fps"} for name, r in res.items()},
        settings={"unit": "frames/s (detection + pose + causal filter)", "ours": ours,
                  "frames": args.frames, "size": f"{cfg.width}x{cfg.height}",
                  "noise": args.noise, "blur": args.blur, "mjpg": args.mjpg,
                  "repeats": args.repeats, "load_average": os.getloadavg()[0]},
        device=device,
    )


if __name__ == "__main__":
    main()
