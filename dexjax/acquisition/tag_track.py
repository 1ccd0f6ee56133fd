"""Tag poses and tracks: camera-frame poses of detected tags, the camera's world pose from the
table tags, and the per-frame world poses of the wrist and the object over a video.

Frames as in dexjax.acquisition.geometry. A frame where a tag is not seen gives no pose for it
(NaN rows and a False flag downstream); nothing is invented here, bridging is the Kalman
filter's job (dexjax.acquisition.kalman).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from dexjax.acquisition.camera import CameraIntrinsics
from dexjax.acquisition.geometry import (
    TagLayout,
    invert_pose,
    matrix_to_pose7,
    pose7_to_matrix,
    pose_matrix,
    rotation_angle_between,
    tag_object_points,
)
from dexjax.acquisition.tag_detect import Detector, DetectorConfig


def tag_pose_candidates(corners: np.ndarray, size: float,
                        intr: CameraIntrinsics) -> list[tuple[np.ndarray, float]]:
    """Both IPPE_SQUARE solutions of one tag: [(T_cam_tag [4, 4], reprojection rms px)], best
    first. A planar square seen nearly face-on has two poses that fit its corners almost
    equally well (the tilt's sign is ambiguous); ``choose_pose`` settles it over time."""
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        tag_object_points(size), np.asarray(corners, float).reshape(4, 1, 2), intr.k, intr.d,
        flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not n:
        raise ValueError("solvePnP(IPPE_SQUARE) found no pose for the tag corners")
    errs = np.asarray(errs, float).ravel()
    out = [(pose_matrix(cv2.Rodrigues(rvecs[i])[0], np.asarray(tvecs[i]).ravel()), float(errs[i]))
           for i in range(n)]
    return sorted(out, key=lambda c: c[1])


def choose_pose(cands: list[tuple[np.ndarray, float]], prev: np.ndarray | None,
                ambiguity_ratio: float = 3.0) -> np.ndarray:
    """The candidate to keep: the best-fitting one, unless the runner-up fits within
    ``ambiguity_ratio`` of it and lies closer in rotation to ``prev`` (the last pose kept)."""
    best = cands[0][0]
    if prev is None or len(cands) < 2 or cands[1][1] > ambiguity_ratio * max(cands[0][1], 1e-3):
        return best
    angles = [rotation_angle_between(prev[:3, :3], c[0][:3, :3]) for c in cands[:2]]
    return cands[int(np.argmin(angles))][0]


def tag_pose(corners: np.ndarray, size: float, intr: CameraIntrinsics) -> np.ndarray:
    """Camera-frame pose T_cam_tag [4, 4] of one tag from its corners [4, 2] (IPPE_SQUARE, the
    better-fitting of its two solutions)."""
    return tag_pose_candidates(corners, size, intr)[0][0]


def camera_in_world(detections: list[dict[int, np.ndarray]], layout: TagLayout,
                    intr: CameraIntrinsics) -> np.ndarray | None:
    """World pose of the camera T_world_cam [4, 4] from the table tags of one or more frames.

    All table-tag corners of all given frames are solved jointly (a static camera), started
    from the IPPE pose of the largest-looking tag and refined by Levenberg-Marquardt. Returns
    None when no table tag is seen.
    """
    world_pts, img_pts, best = [], [], None
    for det in detections:
        for t in layout.table:
            if t.id not in det:
                continue
            corners_w = (pose7_to_matrix(np.asarray(t.pose)) @ np.c_[tag_object_points(t.size),
                                                                       np.ones(4)].T).T[:, :3]
            world_pts.append(corners_w)
            img_pts.append(det[t.id])
            perim = np.sum(np.linalg.norm(np.roll(det[t.id], 1, 0) - det[t.id], axis=1))
            if best is None or perim > best[0]:
                best = (perim, t, det[t.id])
    if best is None:
        return None
    _, t, c = best
    t_cam_world = tag_pose(c, t.size, intr) @ invert_pose(pose7_to_matrix(np.asarray(t.pose)))
    if len(world_pts) > 1:
        rvec = cv2.Rodrigues(t_cam_world[:3, :3])[0]
        tvec = t_cam_world[:3, 3].reshape(3, 1).copy()
        rvec, tvec = cv2.solvePnPRefineLM(np.concatenate(world_pts), np.concatenate(img_pts),
                                          intr.k, intr.d, rvec, tvec)
        t_cam_world = pose_matrix(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return invert_pose(t_cam_world)


@dataclasses.dataclass
class TagTrack:
    """Per-frame raw detections of a video (no filtering).

    Attributes:
        times: [F] seconds (frame index / fps unless the caller gives timestamps).
        world_from_cam: [4, 4] static camera pose, or [F, 4, 4] per frame (NaN where unknown).
        cam_poses: {tag id: [F, 4, 4] T_cam_tag, NaN where not detected}.
        wrist: [F, 7] world pose of the wrist (position m, quaternion w x y z), NaN if not seen.
        object: [F, 7] world pose of the object, NaN if not seen (all NaN without an object tag).
        wrist_valid, object_valid: [F] bool.
    """

    times: np.ndarray
    world_from_cam: np.ndarray
    cam_poses: dict[int, np.ndarray]
    wrist: np.ndarray
    object: np.ndarray
    wrist_valid: np.ndarray
    object_valid: np.ndarray


def track_frames(frames, layout: TagLayout, intr: CameraIntrinsics,
                 cfg: DetectorConfig = DetectorConfig(), fps: float = 25.0,
                 times: np.ndarray | None = None, static_camera: bool = True) -> TagTrack:
    """Detect and pose every tag of ``layout`` in an iterable of frames ([H, W(, 3)] uint8).

    Args:
        static_camera: True solves one camera pose from the table tags of all frames; False solves
            one per frame (a moving camera), leaving frames without table tags unposed.
    """
    detector = Detector(cfg)
    dets: list[dict[int, np.ndarray]] = []
    for frame in frames:
        if frame.shape[0] != intr.height or frame.shape[1] != intr.width:
            raise ValueError(f"frame of size {frame.shape[1]}x{frame.shape[0]}; the camera "
                             f"calibration is for {intr.width}x{intr.height}")
        dets.append(detector(frame))
    n = len(dets)
    if n == 0:
        raise ValueError("no frames to track")
    times = np.arange(n) / fps if times is None else np.asarray(times, float)
    if times.shape != (n,):
        raise ValueError(f"times has shape {times.shape}; expected ({n},)")
    ids = [layout.wrist_id] + ([layout.object_id] if layout.object_id >= 0 else [])
    cam_poses = {i: np.full((n, 4, 4), np.nan) for i in ids}
    for i in ids:
        prev = None
        for f, det in enumerate(dets):
            if i in det:
                prev = choose_pose(tag_pose_candidates(det[i], layout.size_of(i), intr), prev)
                cam_poses[i][f] = prev
    if static_camera:
        w_c = camera_in_world(dets, layout, intr)
        if w_c is None:
            raise ValueError("no table tag seen in any frame: the world frame is unknown (table "
                             f"tag ids {[t.id for t in layout.table]})")
        w_c_frames = np.broadcast_to(w_c, (n, 4, 4))
    else:
        w_c = np.full((n, 4, 4), np.nan)
        for f, det in enumerate(dets):
            p = camera_in_world([det], layout, intr)
            if p is not None:
                w_c[f] = p
        w_c_frames = w_c

    def world_track(tag_id: int, tag_to_x: tuple) -> tuple[np.ndarray, np.ndarray]:
        out = np.full((n, 7), np.nan)
        if tag_id < 0:
            return out, np.zeros(n, bool)
        off = pose7_to_matrix(np.asarray(tag_to_x))
        for f in range(n):
            t = w_c_frames[f] @ cam_poses[tag_id][f] @ off
            if np.all(np.isfinite(t)):
                out[f] = matrix_to_pose7(t)
        return out, np.all(np.isfinite(out), axis=1)

    wrist, wv = world_track(layout.wrist_id, layout.tag_to_wrist)
    obj, ov = world_track(layout.object_id, layout.tag_to_object)
    return TagTrack(times, w_c, cam_poses, wrist, obj, wv, ov)
