"""Synthetic recordings with ground truth: a tag video and a matching glove stream.

For tests, benchmarks and users without hardware. The scene: a textured table (world z up, z = 0)
with the layout's table tags, a wrist tag and an object tag moving on smooth paths whose distance to
the camera sweeps ``distance_range``, each facing the camera within ``max_tilt_deg``. Tags are
cv2.aruco's own tag36h11 images, warped by the exact homography of their pose (rendered at
``supersample`` x resolution and area-averaged, so edges are anti-aliased and unbiased), then the
frame gets lighting changes (a gain that drifts in time and a spatial gradient), Gaussian optical
blur and sensor noise. Dropouts hide the wrist tag behind a skin-coloured occluder.

The glove stream carries a parametric hand (fingers open and close) in the HandMotion wrist frame
(fingers along +y, flexing toward -z, thumb toward -x, the back of the hand +z), placed at the true
wrist pose; it is sampled at ``glove_fps`` on the same clock as the video (first frame at t = 0).

Files written by ``make_recording(out_dir, cfg)``:
    video.avi (MJPG) or frames/*.png, glove.jsonl (dexjax.acquisition.glove_recording format),
    camera.yaml (OpenCV calibration), tags.json (TagLayout), truth.npz (ground truth).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dexjax.acquisition import camera as cam
from dexjax.acquisition import geometry as geo
from dexjax.acquisition import glove_recording as gr
from dexjax.acquisition import tag_detect as td
from dexjax.configs import save_json
from dexjax.results import atomic_open, atomic_path


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Settings of a synthetic recording.

    Attributes:
        num_frames: video frames; fps: video frame rate.
        width, height, focal: image size and focal length (pixels; principal point at the centre).
        distance_range: camera-to-tag distance swept by the moving tags, metres.
        max_tilt_deg: largest tilt of a moving tag away from facing the camera.
        blur_sigma: Gaussian optical blur, pixels. noise_std: sensor noise, grey levels (0-255).
        light_amp: relative amplitude of the lighting drift and gradient.
        supersample: rendering oversampling factor per axis.
        dropouts: (start frame, length) pairs during which the wrist tag is occluded.
        glove_fps: glove sample rate. glove_noise: keypoint noise std, metres.
        video: "avi" (MJPG) or "png" (a folder of lossless frames).
        jpeg_quality: MJPG quality (0-100).
        seed: randomness of texture, noise and path phases.
    """

    num_frames: int = 100
    fps: float = 25.0
    width: int = 1280
    height: int = 720
    focal: float = 900.0
    distance_range: tuple[float, float] = (0.3, 0.8)
    max_tilt_deg: float = 35.0
    blur_sigma: float = 0.7
    noise_std: float = 2.0
    light_amp: float = 0.15
    supersample: int = 3
    dropouts: tuple[tuple[int, int], ...] = ()
    glove_fps: float = 60.0
    glove_noise: float = 0.0005
    video: str = "avi"
    jpeg_quality: int = 95
    seed: int = 0

    def __post_init__(self):
        if self.num_frames < 2 or self.fps <= 0 or self.glove_fps <= 0:
            raise ValueError("SyntheticConfig: num_frames >= 2, fps > 0 and glove_fps > 0 expected")
        lo, hi = self.distance_range
        if not 0.1 <= lo < hi:
            raise ValueError(f"SyntheticConfig.distance_range {self.distance_range}; expected "
                             "0.1 <= near < far (metres)")
        if self.video not in ("avi", "png"):
            raise ValueError(f"SyntheticConfig.video is {self.video!r}; expected 'avi' or 'png'")
        if self.supersample < 1:
            raise ValueError("SyntheticConfig.supersample must be >= 1")
        for s, n in self.dropouts:
            if s < 0 or n < 1 or s + n > self.num_frames:
                raise ValueError(f"SyntheticConfig.dropouts entry {(s, n)} is outside the "
                                 f"{self.num_frames} frames")

    def intrinsics(self) -> cam.CameraIntrinsics:
        k = np.array([[self.focal, 0, (self.width - 1) / 2], [0, self.focal, (self.height - 1) / 2],
                      [0, 0, 1]])
        return cam.CameraIntrinsics.from_arrays(k, np.zeros(5), self.width, self.height)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World pose T_world_cam [4, 4] of an OpenCV camera at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return geo.pose_matrix(np.stack([x, y, z], axis=1), eye)


def default_camera() -> np.ndarray:
    """The camera of the synthetic scene: 0.6 m above the table edge, looking at its middle."""
    return look_at(np.array([0.0, -0.30, 0.55]), np.array([0.0, 0.30, 0.0]))


# --------------------------------------------------------------------------------------------
# Ground-truth motion


def _moving_tag_path(t: np.ndarray, cfg: SyntheticConfig, phase: float, span: float,
                     side: float) -> np.ndarray:
    """Camera-frame poses T_cam_tag [F, 4, 4] of a tag sweeping the distance range, in the left
    (side < 0) or right (side > 0) part of the image."""
    lo, hi = cfg.distance_range
    mid, amp = (lo + hi) / 2, (hi - lo) / 2 * span
    dur = max(t[-1], 1e-6)
    w = 2 * np.pi / dur
    d = mid - amp * np.cos(w * t + phase)  # one full sweep near -> far -> near
    half_fov = np.array([cfg.width, cfg.height]) / 2 / cfg.focal
    x = (side + 0.1 * np.sin(0.7 * w * t + 2 * phase)) * half_fov[0] * d
    y = 0.25 * half_fov[1] * np.sin(1.3 * w * t + phase + 1.0) * d
    tilt = np.radians(cfg.max_tilt_deg)
    rx = tilt * np.sin(1.1 * w * t + phase)
    ry = tilt * 0.8 * np.cos(0.9 * w * t + 3 * phase)
    rz = 0.6 * np.sin(0.5 * w * t + phase)
    base = np.diag([1.0, -1.0, -1.0])  # tag facing the camera, upright in the image
    out = np.empty((t.shape[0], 4, 4))
    for i in range(t.shape[0]):
        r = base @ Rotation.from_euler("xyz", [rx[i], ry[i], rz[i]]).as_matrix()
        out[i] = geo.pose_matrix(r, np.array([x[i], y[i], d[i]]))
    return out


def hand_keypoints(t: np.ndarray) -> np.ndarray:
    """A parametric right hand, [F, 21, 3] metres in the wrist frame (MANO order): fingers along
    +y, flexing toward -z (the palm side), thumb toward -x; flexion opens and closes smoothly."""
    t = np.asarray(t, float)
    bases = {"index": (-0.025, 0.090), "middle": (0.0, 0.095), "ring": (0.021, 0.088),
             "pinky": (0.040, 0.078)}
    lengths = {"index": (0.040, 0.024, 0.020), "middle": (0.045, 0.028, 0.021),
               "ring": (0.042, 0.026, 0.020), "pinky": (0.033, 0.020, 0.018)}
    kp = np.zeros((t.shape[0], 21, 3))
    flex = 0.5 + 0.45 * np.sin(2 * np.pi * 0.4 * t)  # 0..~1 rad per joint
    for j, name in enumerate(("index", "middle", "ring", "pinky")):
        x0, y0 = bases[name]
        base_idx = 5 + 4 * j
        kp[:, base_idx] = [x0, y0, 0.0]
        angle = np.zeros_like(t)
        p = kp[:, base_idx].copy()
        for s, length in enumerate(lengths[name]):
            angle = angle + flex * (1.0 if s == 0 else 1.2)
            p = p + length * np.stack([np.zeros_like(t), np.cos(angle), -np.sin(angle)], axis=1)
            kp[:, base_idx + s + 1] = p
    # Thumb: CMC near the wrist, chain toward -x and forward, curling toward the palm.
    kp[:, 1] = [-0.020, 0.025, -0.010]
    p = kp[:, 1].copy()
    for s, length in enumerate((0.040, 0.032, 0.025)):
        a = 0.5 * flex * (s + 1)
        direction = np.stack([-np.cos(0.6 + 0.3 * s) * np.cos(a), np.sin(0.6 + 0.3 * s)
                              * np.ones_like(t), -np.sin(a)], axis=1)
        p = p + length * direction / np.linalg.norm(direction, axis=1, keepdims=True)
        kp[:, 2 + s] = p
    return kp


@dataclasses.dataclass
class GroundTruth:
    """Ground truth of a synthetic recording.

    Attributes:
        times: [F] video frame times, s.
        world_from_cam: [4, 4].
        cam_tag: {tag id: [F, 4, 4]} camera-frame tag poses (T_cam_tag).
        visible: {tag id: [F] bool} rendered and unoccluded.
        wrist, object: [F, 7] world poses (position m, quaternion w x y z).
        keypoints: [F, 21, 3] wrist frame, at the video frame times.
    """

    times: np.ndarray
    world_from_cam: np.ndarray
    cam_tag: dict[int, np.ndarray]
    visible: dict[int, np.ndarray]
    wrist: np.ndarray
    object: np.ndarray
    keypoints: np.ndarray


def ground_truth(cfg: SyntheticConfig, layout: geo.TagLayout = geo.TagLayout()) -> GroundTruth:
    """The true poses of every tag, the wrist, the object and the hand at each frame."""
    t = np.arange(cfg.num_frames) / cfg.fps
    w_c = default_camera()
    c_w = geo.invert_pose(w_c)
    cam_tag = {tt.id: np.broadcast_to(c_w @ geo.pose7_to_matrix(np.asarray(tt.pose)),
                                      (cfg.num_frames, 4, 4)).copy() for tt in layout.table}
    cam_tag[layout.wrist_id] = _moving_tag_path(t, cfg, phase=0.0, span=1.0, side=-0.17)
    if layout.object_id >= 0:
        cam_tag[layout.object_id] = _moving_tag_path(t, cfg, phase=2.0, span=0.8, side=0.17)
    visible = {i: np.ones(cfg.num_frames, bool) for i in cam_tag}
    for s, n in cfg.dropouts:
        visible[layout.wrist_id][s:s + n] = False

    def world(tag_id, off):
        off = geo.pose7_to_matrix(np.asarray(off))
        return np.stack([geo.matrix_to_pose7(w_c @ m @ off) for m in cam_tag[tag_id]])

    wrist = world(layout.wrist_id, layout.tag_to_wrist)
    obj = (world(layout.object_id, layout.tag_to_object) if layout.object_id >= 0
           else np.full((cfg.num_frames, 7), np.nan))
    return GroundTruth(t, w_c, cam_tag, visible, wrist, obj, hand_keypoints(t))


# --------------------------------------------------------------------------------------------
# Rendering


def tag_image(tag_id: int, cell_px: int = 16) -> np.ndarray:
    """tag36h11 image with a one-cell white quiet zone: [10 c, 10 c] uint8 (c = cell_px)."""
    dictionary = cv2.aruco.getPredefinedDictionary(td.DICTIONARY)
    img = cv2.aruco.generateImageMarker(dictionary, tag_id, 8 * cell_px, borderBits=1)
    return cv2.copyMakeBorder(img, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT,
                              value=255)


def _tag_homography(t_cam_tag: np.ndarray, size: float, k: np.ndarray, cell_px: int) -> np.ndarray:
    """Homography from tag-image pixels to image pixels (pixel centres at integers)."""
    # tag image pixel (u, v) -> tag plane (X, Y): the black square spans pixel edges
    # [c - 0.5, 9c - 0.5] and metres [-L/2, L/2] (Y up).
    sc = size / (8 * cell_px)
    u0 = cell_px - 0.5
    a = np.array([[sc, 0, -size / 2 - sc * u0], [0, -sc, size / 2 + sc * u0], [0, 0, 1]])
    plane = k @ np.column_stack([t_cam_tag[:3, 0], t_cam_tag[:3, 1], t_cam_tag[:3, 3]])
    return plane @ a


def _paste(img: np.ndarray, src: np.ndarray, h: np.ndarray, ss: int, value_scale: float = 1.0):
    """Composite ``src`` (float grey, [h, w]) into ``img`` (float) through homography ``h``."""
    sh, sw = src.shape
    corners = np.array([[-0.5, -0.5], [sw - 0.5, -0.5], [sw - 0.5, sh - 0.5], [-0.5, sh - 0.5]])
    proj = cv2.perspectiveTransform(corners.reshape(-1, 1, 2), h).reshape(-1, 2)
    x0, y0 = np.floor(proj.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(proj.max(axis=0)).astype(int) + 2
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, img.shape[1]), min(y1, img.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    # final pixel x -> supersampled ROI pixel ss (x - x0) + (ss - 1) / 2
    s = np.array([[ss, 0, -ss * x0 + (ss - 1) / 2], [0, ss, -ss * y0 + (ss - 1) / 2], [0, 0, 1]])
    size = ((x1 - x0) * ss, (y1 - y0) * ss)
    hs = s @ h
    warped = cv2.warpPerspective(src, hs, size, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    mask = cv2.warpPerspective(np.ones_like(src), hs, size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if ss > 1:
        warped = cv2.resize(warped, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    roi = img[y0:y1, x0:x1]
    roi *= 1.0 - mask
    roi += warped * value_scale


def _background(cfg: SyntheticConfig, rng: np.random.Generator, w_c: np.ndarray) -> np.ndarray:
    """A grey wall with a textured table plane (float, 0..1)."""
    k = cfg.intrinsics().k
    low = rng.uniform(0.35, 0.55, (9, 16)).astype(np.float32)
    img = cv2.resize(low, (cfg.width, cfg.height), interpolation=cv2.INTER_CUBIC)
    tex = rng.uniform(0.4, 0.7, (40, 60)).astype(np.float32)
    tex = cv2.resize(tex, (1200, 800), interpolation=cv2.INTER_CUBIC)
    tex += rng.normal(0, 0.03, tex.shape).astype(np.float32)
    # texture pixel -> table point (x, y) over [-0.6, 0.6] x [-0.1, 0.7] m
    sc = 1.2 / 1200
    a = np.array([[sc, 0, -0.6], [0, -sc, 0.7], [0, 0, 1]])
    c_w = geo.invert_pose(w_c)
    plane = k @ np.column_stack([c_w[:3, 0], c_w[:3, 1], c_w[:3, 3]])
    _paste(img, tex, plane @ a, 1)
    return img


def _occluder(img: np.ndarray, t_cam_tag: np.ndarray, size: float, k: np.ndarray):
    """Cover a tag with a skin-coloured blob 1.6x its size (a hand passing in front)."""
    pts = geo.tag_object_points(size * 1.6) @ t_cam_tag[:3, :3].T + t_cam_tag[:3, 3]
    uv = (pts @ k.T)[:, :2] / (pts @ k.T)[:, 2:]
    cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), 0.62, lineType=cv2.LINE_AA,
                       shift=4)


def render_frames(cfg: SyntheticConfig, truth: GroundTruth,
                  layout: geo.TagLayout = geo.TagLayout()):
    """Yield the BGR uint8 frames [H, W, 3] of the recording."""
    rng = np.random.default_rng(cfg.seed)
    k = cfg.intrinsics().k
    bg = _background(cfg, rng, truth.world_from_cam)
    cell = 16
    images = {i: tag_image(i, cell).astype(np.float32) / 255.0 * 0.82 + 0.06
              for i in truth.cam_tag}
    yy, xx = np.mgrid[0:cfg.height, 0:cfg.width].astype(np.float32)
    for f in range(cfg.num_frames):
        img = bg.copy()
        for i, poses in truth.cam_tag.items():
            size = layout.size_of(i)
            if poses[f][2, 3] <= 0.05:
                continue
            _paste(img, images[i], _tag_homography(poses[f], size, k, cell), cfg.supersample)
            if not truth.visible[i][f]:
                _occluder(img, poses[f], size, k)
        ph = 2 * np.pi * f / cfg.num_frames
        gain = 1.0 + cfg.light_amp * (np.sin(ph * 1.5 + cfg.seed) + ((xx / cfg.width - 0.5)
                                                                     * np.cos(ph) + (yy / cfg.height
                                                                                     - 0.5) * 0.5))
        img = img * gain
        if cfg.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma)
        img = img * 255.0 + rng.normal(0, cfg.noise_std, img.shape).astype(np.float32)
        grey = np.clip(np.round(img), 0, 255).astype(np.uint8)
        yield cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def write_video(path: str | Path, frames, fps: float, quality: int = 95) -> Path:
    """Write BGR frames as an MJPG .avi, or as numbered PNGs when ``path`` has no suffix; each
    file atomically (dexjax.results.atomic_path). Raises ValueError on no frames."""
    path = Path(path)
    if path.suffix == "":
        path.mkdir(parents=True, exist_ok=True)
        for i, fr in enumerate(frames):
            with atomic_path(path / f"{i:06d}.png") as tmp:
                if not cv2.imwrite(str(tmp), fr):
                    raise OSError(f"could not write {path / f'{i:06d}.png'}")
        return path
    writer = None
    with atomic_path(path) as tmp:
        try:
            for fr in frames:
                if writer is None:
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"MJPG"), fps,
                                             (fr.shape[1], fr.shape[0]), True)
                    if not writer.isOpened():
                        raise RuntimeError(f"cv2.VideoWriter cannot write MJPG to {path}")
                    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
                writer.write(fr)
        finally:
            if writer is not None:
                writer.release()
        if writer is None:
            raise ValueError(f"write_video {path}: no frames; expected at least one")
    return path


def glove_recording(cfg: SyntheticConfig, truth: GroundTruth,
                    rng: np.random.Generator) -> gr.GloveRecording:
    """The glove stream of the recording: keypoints at the true wrist pose, sampled at glove_fps."""
    duration = truth.times[-1]
    tg = np.arange(int(np.ceil(duration * cfg.glove_fps)) + 1) / cfg.glove_fps
    kp = hand_keypoints(tg) + rng.normal(0, cfg.glove_noise, (tg.shape[0], 21, 3))
    kp[:, 0] = 0.0
    # studio frame = world frame here; the hand pose interpolated from the truth
    pos = np.stack([np.interp(tg, truth.times, truth.wrist[:, j]) for j in range(3)], axis=1)
    slerp = Slerp(truth.times, Rotation.from_quat(truth.wrist[:, 3:], scalar_first=True))
    quat = slerp(np.clip(tg, truth.times[0], truth.times[-1])).as_quat(scalar_first=True)
    return gr.GloveRecording(tg, kp, pos, quat, {"side": "right", "source": "synthetic"})


def make_recording(out_dir: str | Path, cfg: SyntheticConfig = SyntheticConfig(),
                   layout: geo.TagLayout = geo.TagLayout()) -> dict[str, Path]:
    """Write a complete synthetic recording into ``out_dir``. Returns the paths by role."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth = ground_truth(cfg, layout)
    video = out / ("video.avi" if cfg.video == "avi" else "frames")
    write_video(video, render_frames(cfg, truth, layout), cfg.fps, cfg.jpeg_quality)
    rng = np.random.default_rng(cfg.seed + 1)
    paths = {"video": video,
             "glove": gr.save_recording(out / "glove.jsonl", glove_recording(cfg, truth, rng)),
             "camera": cam.save_intrinsics(out / "camera.yaml", cfg.intrinsics()),
             "tags": save_json(layout, out / "tags.json"),
             "truth": out / "truth.npz"}
    save_truth(paths["truth"], truth)
    return paths


def save_truth(path: str | Path, truth: GroundTruth) -> Path:
    arrays = {"times": truth.times, "world_from_cam": truth.world_from_cam, "wrist": truth.wrist,
              "object": truth.object, "keypoints": truth.keypoints}
    for i in truth.cam_tag:
        arrays[f"cam_tag_{i}"] = truth.cam_tag[i]
        arrays[f"visible_{i}"] = truth.visible[i]
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def load_truth(path: str | Path) -> GroundTruth:
    with np.load(path, allow_pickle=False) as z:
        ids = sorted(int(k.split("_")[-1]) for k in z.files if k.startswith("cam_tag_"))
        return GroundTruth(z["times"], z["world_from_cam"], {i: z[f"cam_tag_{i}"] for i in ids},
                           {i: z[f"visible_{i}"] for i in ids}, z["wrist"], z["object"],
                           z["keypoints"])
