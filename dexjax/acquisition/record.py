"""A recorded demonstration -> HandMotion: tag track + glove stream, synchronised and filtered.

Shape letters: F video frames, S glove samples, T output frames.

Time: video frame i is at ``i / video_fps`` seconds (t = 0 at the first frame). A glove sample
at glove time ``tg`` is at video time ``tg - tg0 + glove_offset_s`` where ``tg0`` is the first
glove sample's time: ``glove_offset_s`` is the video time of the first glove sample (0 when both
start together), given or estimated (``auto_sync``: the lag that best aligns the wrist's speed
seen by the tags with the glove hand's speed, a frame-independent signal; see
``estimate_glove_offset``). Glove keypoints are linearly
interpolated onto the output grid; output frames outside the glove's span get NaN keypoints.

Poses: the wrist pose is the wrist tag's world pose composed with the layout's fixed
``tag_to_wrist``; the object's likewise. Both go through the constant-velocity Kalman filter /
RTS smoother (dexjax.acquisition.kalman) onto a fixed-rate grid. Output frames farther than
``max_gap_s`` from a detection are not invented: their wrist pose and keypoints are NaN (the
retargeter reports them as NaN frames) and ``meta['missing_frames']`` counts them.

Keypoints: the glove's hand frame is turned into the HandMotion wrist frame by the fixed rotation
``glove_to_wrist`` (identity when the glove is set up in dexjax's convention: fingers +y, palm
toward -z, thumb toward -x).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dexjax.acquisition import camera as cam
from dexjax.acquisition import geometry as geo
from dexjax.acquisition import glove_recording as gr
from dexjax.acquisition import kalman as kf
from dexjax.acquisition import tag_detect as td
from dexjax.acquisition import tag_track as tk
from dexjax.data.containers import HandMotion
from dexjax.progress import iterate


@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """How a recording becomes a HandMotion.

    Attributes:
        fps: output frames per second (<= 0: the video's own rate).
        glove_offset_s: video time of the first glove sample, seconds.
        auto_sync: estimate the offset from the motion instead (``estimate_glove_offset``),
            searching +-``max_sync_lag_s`` around ``glove_offset_s``.
        max_sync_lag_s: search range of the estimate, seconds.
        glove_to_wrist: rotation (w, x, y, z) from the glove's hand frame to the wrist frame.
        max_gap_s: output frames farther than this from a wrist detection are NaN.
        static_camera: one camera pose from the table tags of all frames (else per frame).
        kalman: filter/smoother settings (its out_fps is replaced by ``fps``).
        detector: tag detector settings.
        name: HandMotion name (meta).
    """

    fps: float = 0.0
    glove_offset_s: float = 0.0
    auto_sync: bool = False
    max_sync_lag_s: float = 1.0
    glove_to_wrist: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    max_gap_s: float = 0.5
    static_camera: bool = True
    kalman: kf.KalmanConfig = kf.KalmanConfig()
    detector: td.DetectorConfig = td.DetectorConfig()
    name: str = "recording"

    def __post_init__(self):
        if not np.isfinite(self.fps):
            raise ValueError(f"RecordConfig.fps is {self.fps!r}; expected a number (<= 0: video)")
        if len(self.glove_to_wrist) != 4 or not np.isclose(np.linalg.norm(self.glove_to_wrist), 1,
                                                            atol=1e-3):
            raise ValueError(f"RecordConfig.glove_to_wrist is {self.glove_to_wrist!r}; expected a "
                             "unit quaternion (w, x, y, z)")
        if not self.max_sync_lag_s > 0:
            raise ValueError(f"RecordConfig.max_sync_lag_s is {self.max_sync_lag_s!r}; "
                             "expected > 0 seconds")
        if not self.max_gap_s > 0:
            raise ValueError(f"RecordConfig.max_gap_s is {self.max_gap_s!r}; expected > 0 seconds")


def glove_on_grid(rec: gr.GloveRecording, out_t: np.ndarray, offset_s: float = 0.0,
                  glove_to_wrist=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """Glove keypoints [T, 21, 3] (wrist frame) at video times ``out_t`` [T]; NaN farther than
    half a glove sample outside the glove's span."""
    tv = rec.times - rec.times[0] + offset_s
    flat = rec.keypoints.reshape(rec.keypoints.shape[0], -1)
    kp = np.stack([np.interp(out_t, tv, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    tol = 0.5 * float(np.median(np.diff(tv))) if tv.size > 1 else 1e-9  # half a glove sample
    outside = (out_t < tv[0] - tol) | (out_t > tv[-1] + tol)
    kp[outside] = np.nan
    rot = Rotation.from_quat(np.asarray(glove_to_wrist, float), scalar_first=True).as_matrix()
    return kp.reshape(-1, 21, 3) @ rot.T


def _speed(t: np.ndarray, pos: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """|d pos / dt| [G] on ``grid`` from positions [N, 3] at times [N] (NaN rows skipped; NaN
    outside the measured span)."""
    ok = np.isfinite(pos).all(axis=1)
    p = np.stack([np.interp(grid, t[ok], pos[ok, j]) for j in range(3)], axis=1)
    v = np.linalg.norm(np.gradient(p, grid, axis=0), axis=1)
    v[(grid < t[ok][0]) | (grid > t[ok][-1])] = np.nan
    return v


def estimate_glove_offset(times: np.ndarray, wrist_pos: np.ndarray, rec: gr.GloveRecording,
                          guess_s: float = 0.0, max_lag_s: float = 1.0,
                          rate: float = 100.0) -> float:
    """The video time of the first glove sample that best aligns the two speed profiles.

    The wrist's speed from the tags and the glove hand's speed from the studio positions do not
    depend on either frame, so their normalised cross-correlation over lags in
    ``guess_s +- max_lag_s`` (step 1 / rate, refined by a parabola through the peak) gives the
    offset without calibrating the two frames to each other.

    Args:
        times: [T] video times, s; wrist_pos: [T, 3] (NaN where unknown), e.g. the filtered track.
        rec: the glove recording (its hand_pos [S, 3] is used).
    """
    grid = np.arange(times[0], times[-1], 1.0 / rate)
    v_cam = _speed(times, wrist_pos, grid)
    tg = rec.times - rec.times[0]
    lags = guess_s + np.arange(-max_lag_s, max_lag_s + 1e-9, 1.0 / rate)
    scores = np.full(lags.shape, -np.inf)
    for i, lag in enumerate(lags):
        v_glove = _speed(tg + lag, rec.hand_pos, grid)
        ok = np.isfinite(v_cam) & np.isfinite(v_glove)
        if ok.sum() < rate * 0.5:  # need half a second of overlap
            continue
        a, b = v_cam[ok] - v_cam[ok].mean(), v_glove[ok] - v_glove[ok].mean()
        denom = np.sqrt(np.sum(a * a) * np.sum(b * b))
        if denom > 0:
            scores[i] = np.sum(a * b) / denom
    k = int(np.argmax(scores))
    if not np.isfinite(scores[k]):
        raise ValueError("estimate_glove_offset: the glove and video tracks never overlap by "
                         f"0.5 s within {guess_s:g} +- {max_lag_s:g} s")
    if 0 < k < len(lags) - 1 and np.all(np.isfinite(scores[k - 1:k + 2])):
        y0, y1, y2 = scores[k - 1:k + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            return float(lags[k] + 0.5 * (y0 - y2) / den / rate)
    return float(lags[k])


def filter_pose_track(times: np.ndarray, poses: np.ndarray, valid: np.ndarray, out_t: np.ndarray,
                      cfg: kf.KalmanConfig, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Filter a [F, 7] pose track onto ``out_t``. Returns poses [T, 7] (NaN where the nearest
    detection is farther than ``max_gap_s``) and the position std [T, 3] (m)."""
    pos = kf.filter_positions(times, poses[:, :3], cfg, valid, out_t)
    rot = kf.filter_orientations(times, poses[:, 3:], cfg, valid, out_t)
    det_t = times[valid]
    j = np.clip(np.searchsorted(det_t, out_t), 1, max(det_t.size - 1, 1))
    nearest = np.minimum(np.abs(out_t - det_t[j - 1]), np.abs(out_t - det_t[np.minimum(
        j, det_t.size - 1)]))
    missing = (nearest > max_gap_s) | ~np.isfinite(pos.values).all(axis=1)
    out = np.concatenate([pos.values, rot.values], axis=1)
    out[missing] = np.nan
    return out, pos.std


def assemble(track: tk.TagTrack, rec: gr.GloveRecording | None, cfg: RecordConfig = RecordConfig(),
             video_fps: float = 25.0) -> HandMotion:
    """A TagTrack and a glove recording -> HandMotion on a fixed-rate grid.

    Without a glove recording the keypoints are NaN (pose-only recordings, e.g. the object alone).
    """
    if not track.wrist_valid.any():
        raise ValueError("the wrist tag was never detected: no wrist pose to build a HandMotion")
    if rec is not None and rec.times.size > 1 and np.ptp(rec.times) <= 0:
        raise ValueError(f"glove recording: all {rec.times.size} samples have the time "
                         f"{float(rec.times[0])!r} s; expected increasing timestamps")
    fps = cfg.fps if cfg.fps > 0 else video_fps
    kcfg = dataclasses.replace(cfg.kalman, out_fps=fps)
    out_t = kf.output_times(track.times, fps)
    wrist, wrist_std = filter_pose_track(track.times, track.wrist, track.wrist_valid, out_t, kcfg,
                                         cfg.max_gap_s)
    obj = None
    if track.object_valid.any():
        obj, _ = filter_pose_track(track.times, track.object, track.object_valid, out_t, kcfg,
                                   cfg.max_gap_s)
    offset = cfg.glove_offset_s
    if rec is not None and cfg.auto_sync:
        offset = estimate_glove_offset(out_t, wrist[:, :3], rec, cfg.glove_offset_s,
                                       cfg.max_sync_lag_s)
    if rec is not None:
        kp = glove_on_grid(rec, out_t, offset, cfg.glove_to_wrist)
    else:
        kp = np.full((out_t.shape[0], 21, 3), np.nan)
    missing = ~np.isfinite(wrist).all(axis=1)
    kp[missing] = np.nan
    if rec is not None and not np.isfinite(kp).all(axis=(1, 2)).any():
        span = float(rec.times[-1] - rec.times[0])
        raise ValueError(f"the glove recording (0 to {span:.3g} s, shifted by a glove offset of "
                         f"{offset:g} s) does not overlap the video ({out_t[0]:.3g} to "
                         f"{out_t[-1]:.3g} s): no frame has glove keypoints; check "
                         "--glove-offset-s")
    meta = {"name": cfg.name, "source": "dexjax record",
            "video_frames": int(track.times.shape[0]),
            "wrist_detections": int(track.wrist_valid.sum()),
            "object_detections": int(track.object_valid.sum()),
            "missing_frames": int(missing.sum()),
            "glove_missing_frames": int((~np.isfinite(kp).all(axis=(1, 2)) & ~missing).sum()),
            "wrist_pos_std_m_median": float(np.nanmedian(wrist_std)),
            "smoothed": bool(kcfg.smooth), "glove_offset_s": float(offset),
            "auto_sync": bool(cfg.auto_sync)}
    if rec is not None:
        meta["glove_samples"] = int(rec.times.shape[0])
        # lines of the .jsonl that were skipped when read (dexjax.acquisition.glove_recording)
        meta["glove_skipped_lines"] = int(rec.meta.get("skipped_lines", 0))
        meta["glove_skipped"] = dict(rec.meta.get("skipped", {}))
    return HandMotion(kp, wrist[:, :3], wrist[:, 3:], float(fps), object_pose=obj, meta=meta)


def record(video: str | Path, glove: str | Path | None, camera: str | Path,
           layout: geo.TagLayout = geo.TagLayout(), cfg: RecordConfig = RecordConfig(),
           video_fps: float | None = None) -> tuple[HandMotion, tk.TagTrack]:
    """Process a recording on disk: video (file or folder of images), glove .jsonl (or None),
    camera calibration (YAML/JSON). Returns the HandMotion and the raw tag track. Progress of the
    tag detection, per frame, goes to stderr (dexjax.progress)."""
    intr = cam.load_intrinsics(camera)
    vfps = cam.video_fps(video) if video_fps is None else float(video_fps)
    frames = iterate(cam.read_video(video), cam.video_frame_count(video), "record: tag detection",
                     unit="frames")
    track = tk.track_frames(frames, layout, intr, cfg.detector, fps=vfps,
                            static_camera=cfg.static_camera)
    rec = gr.load_recording(glove) if glove is not None else None
    return assemble(track, rec, cfg, vfps), track
