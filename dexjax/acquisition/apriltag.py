"""AprilTag (tag36h11) detection and poses with OpenCV's aruco module (OpenCV >= 4.7 API).

Frames and conventions:
- A tag's frame: origin at the centre of its black square, x to the right and y up in the tag
  image, z out of the printed face. Its corners, in detection order (top-left, top-right,
  bottom-right, bottom-left of the image) are (-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0),
  (-L/2, -L/2, 0) with L the side of the black square (metres).
- The camera frame is OpenCV's (x right, y down, z forward). The world frame is set by tags on the
  table whose world poses are known (``TagLayout.table``).
- Poses are 4x4 homogeneous matrices ``T_a_b`` (a <- b) or 7-vectors (position m, quaternion
  w, x, y, z) where they leave this module.

A frame where a tag is not seen gives no pose for it (NaN rows and a False flag downstream);
nothing is invented here, bridging is the Kalman filter's job (dexjax.acquisition.kalman).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from dexjax.results import atomic_path, atomic_write_text

DICTIONARY = cv2.aruco.DICT_APRILTAG_36h11
_REFINE = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


# --------------------------------------------------------------------------------------------
# Pose helpers (numpy)


def pose_matrix(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """[3, 3] rotation and [3] translation -> [4, 4]."""
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def pose7_to_matrix(pose: np.ndarray) -> np.ndarray:
    """[7] position + quaternion (w, x, y, z) -> [4, 4]."""
    pose = np.asarray(pose, float)
    rot = Rotation.from_quat(pose[3:7], scalar_first=True).as_matrix()
    return pose_matrix(rot, pose[:3])


def matrix_to_pose7(t: np.ndarray) -> np.ndarray:
    """[4, 4] -> [7] position + unit quaternion (w, x, y, z) with w >= 0."""
    q = Rotation.from_matrix(t[:3, :3]).as_quat(scalar_first=True)
    q = q if q[0] >= 0 else -q
    return np.concatenate([t[:3, 3], q])


def invert_pose(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid [4, 4] transform."""
    rot = t[:3, :3]
    return pose_matrix(rot.T, -rot.T @ t[:3, 3])


def rotation_angle_between(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Angle (rad) of r1^T r2 for [..., 3, 3] rotation matrices."""
    rel = np.swapaxes(r1, -1, -2) @ r2
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def tag_object_points(size: float) -> np.ndarray:
    """[4, 3] corners of a tag of side ``size`` (m) in its own frame, detection order."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


# --------------------------------------------------------------------------------------------
# Camera intrinsics


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera with OpenCV distortion.

    Attributes:
        matrix: [3, 3] camera matrix (fx, fy, cx, cy in pixels), as nested tuples.
        dist: distortion coefficients (k1, k2, p1, p2[, k3, ...]); empty for none.
        width, height: image size in pixels.
    """

    matrix: tuple[tuple[float, float, float], ...]
    dist: tuple[float, ...]
    width: int
    height: int

    def __post_init__(self):
        k = np.asarray(self.matrix, float)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"CameraIntrinsics.matrix is {self.matrix!r}; expected a 3x3 camera "
                             "matrix with positive focal lengths")
        if len(self.dist) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"CameraIntrinsics.dist has {len(self.dist)} values; expected 0, 4, "
                             "5, 8, 12 or 14 (OpenCV's distortion models)")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraIntrinsics image size {self.width}x{self.height}; "
                             "expected positive pixels")

    @property
    def k(self) -> np.ndarray:
        return np.asarray(self.matrix, float)

    @property
    def d(self) -> np.ndarray:
        return np.asarray(self.dist, float) if self.dist else np.zeros(5)

    @classmethod
    def from_arrays(cls, k: np.ndarray, dist, width: int, height: int) -> "CameraIntrinsics":
        k = np.asarray(k, float).reshape(3, 3)
        d = tuple(float(v) for v in np.asarray(dist, float).ravel())
        return cls(tuple(tuple(float(v) for v in row) for row in k), d, int(width), int(height))


# Key names used by OpenCV's calibration samples, ROS camera_info files and common tools.
_K_KEYS = ("camera_matrix", "cameraMatrix", "K", "k", "intrinsic_matrix", "mtx")
_D_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "dist_coeff", "D", "d", "dist")
_W_KEYS = ("image_width", "width", "imageWidth")
_H_KEYS = ("image_height", "height", "imageHeight")


def _json_matrix(v) -> np.ndarray:
    if isinstance(v, dict) and "data" in v:  # {"rows": 3, "cols": 3, "data": [...]} (ROS, OpenCV)
        return np.asarray(v["data"], float)
    return np.asarray(v, float)


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read intrinsics from an OpenCV calibration file: YAML/XML (cv2.FileStorage) or JSON.

    Recognised keys: camera matrix as one of camera_matrix / cameraMatrix / K / mtx, distortion
    as distortion_coefficients / dist_coeffs / distCoeffs / D, size as image_width/image_height
    (or width/height). Raises ValueError naming the file and the missing key.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"camera calibration file {path} does not exist")
    if path.suffix.lower() == ".json":
        data = json.loads(path.read_text())
        def get(keys):
            return next((_json_matrix(data[k]) for k in keys if k in data), None)
    else:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise ValueError(f"{path}: cv2.FileStorage could not open it as YAML/XML")

        def get(keys):
            for k in keys:
                node = fs.getNode(k)
                if node.empty():
                    continue
                if node.isInt() or node.isReal():
                    return np.asarray(node.real(), float)
                if node.isSeq():
                    return np.asarray([node.at(i).real() for i in range(node.size())], float)
                m = node.mat()  # an opencv-matrix map {rows, cols, dt, data}
                if m is None:
                    raise ValueError(f"{path}: key {k!r} is neither a number, a list nor a matrix")
                return np.asarray(m, float)
            return None
    k, d, w, h = get(_K_KEYS), get(_D_KEYS), get(_W_KEYS), get(_H_KEYS)
    for name, v, keys in (("camera matrix", k, _K_KEYS), ("image width", w, _W_KEYS),
                          ("image height", h, _H_KEYS)):
        if v is None:
            raise ValueError(f"{path}: no {name}; expected one of the keys {list(keys)}")
    if k.size != 9:
        raise ValueError(f"{path}: camera matrix has {k.size} values; expected 9")
    d = np.zeros(0) if d is None else d.ravel()
    return CameraIntrinsics.from_arrays(k, d, int(np.ravel(w)[0]), int(np.ravel(h)[0]))


def save_intrinsics(path: str | Path, intr: CameraIntrinsics) -> Path:
    """Write intrinsics as OpenCV YAML/XML (cv2.FileStorage) or JSON, by the suffix, atomically."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        data = {"image_width": intr.width, "image_height": intr.height,
                "camera_matrix": {"rows": 3, "cols": 3, "data": intr.k.ravel().tolist()},
                "distortion_coefficients": {"rows": 1, "cols": len(intr.dist),
                                            "data": list(intr.dist)}}
        return atomic_write_text(path, json.dumps(data, indent=2) + "\n")
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", intr.width)
        fs.write("image_height", intr.height)
        fs.write("camera_matrix", intr.k)
        fs.write("distortion_coefficients", intr.d.reshape(1, -1))
        fs.release()
    return path


# --------------------------------------------------------------------------------------------
# Tag layout


@dataclasses.dataclass(frozen=True)
class TableTag:
    """A tag fixed on the table: id, side (m) and world pose (position m, quaternion w, x, y, z)."""

    id: int
    size: float
    pose: tuple[float, float, float, float, float, float, float]


@dataclasses.dataclass(frozen=True)
class TagLayout:
    """Which tags set the world frame and which ones ride on the wrist and the object.

    Attributes:
        table: the table tags (at least one) with their world poses.
        wrist_id, wrist_size: the tag on the back of the hand and its side (m).
        tag_to_wrist: pose of the wrist (keypoint 0, the HandMotion wrist frame) in the wrist tag's
            frame, position m + quaternion (w, x, y, z); a fixed transform, measured once.
        object_id, object_size: the object's tag; object_id -1 means no object.
        tag_to_object: pose of the object's frame in its tag's frame.
    """

    table: tuple[TableTag, ...] = (
        TableTag(0, 0.08, (-0.25, 0.10, 0.0, 1.0, 0.0, 0.0, 0.0)),
        TableTag(1, 0.08, (0.25, 0.10, 0.0, 1.0, 0.0, 0.0, 0.0)),
        TableTag(2, 0.08, (-0.25, 0.45, 0.0, 1.0, 0.0, 0.0, 0.0)),
        TableTag(3, 0.08, (0.25, 0.45, 0.0, 1.0, 0.0, 0.0, 0.0)),
    )
    wrist_id: int = 10
    wrist_size: float = 0.05
    tag_to_wrist: tuple[float, ...] = (0.0, -0.05, -0.025, 1.0, 0.0, 0.0, 0.0)
    object_id: int = 20
    object_size: float = 0.05
    tag_to_object: tuple[float, ...] = (0.0, 0.0, -0.05, 1.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        if not self.table:
            raise ValueError("TagLayout.table is empty; expected at least one table tag")
        ids = [t.id for t in self.table] + [self.wrist_id] + ([self.object_id]
                                                             if self.object_id >= 0 else [])
        if len(set(ids)) != len(ids):
            raise ValueError(f"TagLayout: tag ids {ids} are not distinct")
        for i in ids:
            if not 0 <= i < 587:
                raise ValueError(f"TagLayout: tag id {i}; tag36h11 has ids 0..586")
        for t in self.table:
            if t.size <= 0 or len(t.pose) != 7:
                raise ValueError(f"TagLayout.table tag {t.id}: size {t.size}, pose {t.pose}; "
                                 "expected size > 0 and a 7-D pose")
        for name in ("tag_to_wrist", "tag_to_object"):
            if len(getattr(self, name)) != 7:
                raise ValueError(f"TagLayout.{name} has {len(getattr(self, name))} values; "
                                 "expected 7 (position, quaternion w x y z)")
        if self.wrist_size <= 0 or (self.object_id >= 0 and self.object_size <= 0):
            raise ValueError("TagLayout: tag sizes must be positive")

    def size_of(self, tag_id: int) -> float | None:
        for t in self.table:
            if t.id == tag_id:
                return t.size
        if tag_id == self.wrist_id:
            return self.wrist_size
        if tag_id == self.object_id:
            return self.object_size
        return None


def load_layout(path: str | Path) -> TagLayout:
    """Read a TagLayout from JSON (the format of dexjax.configs.save_json)."""
    from dexjax.configs import load_json

    return load_json(TagLayout, path)


# --------------------------------------------------------------------------------------------
# Detection


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Detector settings.

    Attributes:
        refine: corner refinement, one of none | subpix | contour | apriltag. ``subpix`` (the
            default) reaches ~0.1 px corners at the cost of the plain detector; ``apriltag``
            is a little more accurate but ~60x slower (FACTS.md 6).
        subpix_win: half window of cornerSubPix in pixels (upper bound; OpenCV also scales it
            with the tag's module size by ``subpix_rel_win``).
        subpix_rel_win: window relative to the tag's module (cell) size.
        subpix_max_iter, subpix_eps: cornerSubPix stopping criteria (iterations, pixels).
        min_perimeter_rate: smallest tag perimeter as a fraction of the image's larger side.
        edge_refine: after OpenCV's refinement, fit a straight line to each side of the black
            square (mid-level crossings of intensity profiles across the edge, total least
            squares) and intersect the lines; ~0.05 px corners for ~0.5 ms per tag
            (``refine_corners_edges``).
        edge_passes: how many times the edge fit is repeated from its own corners.
        thresh_win_min, thresh_win_max, thresh_win_step: adaptive-threshold window sizes (px).
            One scale of 13 px (OpenCV's default is three: 3, 13, 23) halves the detection time
            and found the same tags on the benchmark (tags 40-150 px wide); widen the range for
            much smaller or larger tags.
    """

    refine: str = "subpix"
    subpix_win: int = 5
    subpix_rel_win: float = 1.0
    subpix_max_iter: int = 100
    subpix_eps: float = 0.005
    min_perimeter_rate: float = 0.03
    edge_refine: bool = True
    edge_passes: int = 1
    thresh_win_min: int = 13
    thresh_win_max: int = 13
    thresh_win_step: int = 10

    def __post_init__(self):
        if self.refine not in _REFINE:
            raise ValueError(f"DetectorConfig.refine is {self.refine!r}; expected one of "
                             f"{sorted(_REFINE)}")
        if self.subpix_win < 1 or self.subpix_max_iter < 1 or self.subpix_eps <= 0:
            raise ValueError("DetectorConfig: subpix_win, subpix_max_iter must be >= 1 and "
                             "subpix_eps > 0")
        if not 3 <= self.thresh_win_min <= self.thresh_win_max or self.thresh_win_step < 1:
            raise ValueError(f"DetectorConfig threshold windows {self.thresh_win_min}.."
                             f"{self.thresh_win_max} step {self.thresh_win_step}; expected "
                             "3 <= min <= max and step >= 1")
        if not 0 < self.min_perimeter_rate < 4:
            raise ValueError(f"DetectorConfig.min_perimeter_rate {self.min_perimeter_rate}; "
                             "expected in (0, 4)")


def make_detector(cfg: DetectorConfig = DetectorConfig()) -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for tag36h11 with the configured corner refinement."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = _REFINE[cfg.refine]
    params.cornerRefinementWinSize = cfg.subpix_win
    params.relativeCornerRefinmentWinSize = cfg.subpix_rel_win
    params.cornerRefinementMaxIterations = cfg.subpix_max_iter
    params.cornerRefinementMinAccuracy = cfg.subpix_eps
    params.minMarkerPerimeterRate = cfg.min_perimeter_rate
    params.adaptiveThreshWinSizeMin = cfg.thresh_win_min
    params.adaptiveThreshWinSizeMax = cfg.thresh_win_max
    params.adaptiveThreshWinSizeStep = cfg.thresh_win_step
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARY), params)


def refine_corners_edges(grey: np.ndarray, corners: np.ndarray, passes: int = 1,
                         max_shift_px: float = 2.0, samples: int = 24,
                         profile: int = 17) -> np.ndarray:
    """Corners of tags' black squares, refined by fitting their four sides.

    For each side, ``samples`` intensity profiles across the edge (``profile`` points over half
    a module either way) are sampled bilinearly along the middle 76 % of the side; the edge point
    of a profile is where the intensity first crosses the mean of its dark and light ends
    (unbiased for a symmetric blur). A total-least-squares line through the edge points of each
    side (low-contrast profiles, e.g. an occluded stretch, dropped) and the intersections of
    consecutive lines give the corners. A tag whose fit is not possible, or would move a corner
    by more than ``max_shift_px``, keeps its input corners. All tags go through one remap.

    Args:
        grey: [H, W] image (float32 preferred), pixel centres at integer coordinates.
        corners: [4, 2] or [M, 4, 2] pixels, in order around each square.
    Returns:
        refined corners, the shape of ``corners``.
    """
    img = grey if grey.dtype == np.float32 else grey.astype(np.float32)
    c0 = np.asarray(corners, float)
    single = c0.ndim == 2
    c0 = c0[None] if single else c0
    c = c0.copy()
    keep = np.ones(c.shape[0], bool)
    ts = np.linspace(0.12, 0.88, samples)
    unit = np.linspace(-1.0, 1.0, profile)
    for _ in range(passes):
        a, b = c, np.roll(c, -1, axis=1)  # side k runs from corner k to corner k + 1: [M, 4, 2]
        length = np.linalg.norm(b - a, axis=-1)
        keep &= length.min(axis=1) >= 8
        d = (b - a) / np.maximum(length, 1e-9)[..., None]
        n = np.stack([-d[..., 1], d[..., 0]], axis=-1)
        out = np.sum(n * ((a + b) / 2 - c.mean(axis=1, keepdims=True)), axis=-1) < 0
        n = np.where(out[..., None], -n, n)  # outward: the dark inside at negative offsets
        half = np.clip(length.mean(axis=1) / 16.0, 1.5, 6.0)  # half a module, [M]
        offs = unit[None, :] * half[:, None]  # [M, P]
        along = a[:, :, None, :] + (ts[None, None, :, None] * length[..., None, None]
                                    * d[:, :, None, :])  # [M, 4, S, 2]
        pts = along[:, :, :, None, :] + offs[:, None, None, :, None] * n[:, :, None, None, :]
        m = c.shape[0]
        flat = pts.reshape(m * 4 * samples, profile, 2).astype(np.float32)
        prof = cv2.remap(img, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(m, 4, samples, profile)
        lo, hi = prof[..., :2].mean(axis=-1), prof[..., -2:].mean(axis=-1)
        contrast = hi - lo
        mid = (lo + hi) / 2
        first = np.argmax(prof >= mid[..., None], axis=-1)  # [M, 4, S]
        ok = (contrast > 0.5 * np.median(contrast, axis=-1, keepdims=True)) & (first > 0)
        keep &= np.all(ok.sum(axis=-1) >= 4, axis=1)
        i1 = np.maximum(first, 1)
        p0 = np.take_along_axis(prof, (i1 - 1)[..., None], axis=-1)[..., 0]
        p1 = np.take_along_axis(prof, i1[..., None], axis=-1)[..., 0]
        step = (offs[:, 1] - offs[:, 0])[:, None, None]
        o = (np.take_along_axis(np.broadcast_to(offs[:, None, None, :], prof.shape),
                                (i1 - 1)[..., None], axis=-1)[..., 0]
             + (mid - p0) / np.maximum(p1 - p0, 1e-6) * step)
        edge = along + o[..., None] * n[:, :, None, :]  # [M, 4, S, 2]
        w = ok.astype(float)[..., None]
        mean = (w * edge).sum(axis=2) / np.maximum(w.sum(axis=2), 1.0)  # [M, 4, 2]
        e = (edge - mean[:, :, None, :]) * np.sqrt(w)
        cxx, cyy = (e[..., 0] ** 2).sum(-1), (e[..., 1] ** 2).sum(-1)
        cxy = (e[..., 0] * e[..., 1]).sum(-1)
        ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # principal direction of each side
        u = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        # corner k = intersection of side k-1 (p + s u) and side k (q + t v)
        p, up = np.roll(mean, 1, axis=1), np.roll(u, 1, axis=1)
        q, v = mean, u
        det = up[..., 0] * (-v[..., 1]) - (-v[..., 0]) * up[..., 1]
        rhs = q - p
        s_ = (rhs[..., 0] * (-v[..., 1]) - (-v[..., 0]) * rhs[..., 1]) / np.where(
            np.abs(det) > 1e-9, det, np.nan)
        new = p + s_[..., None] * up
        shift = np.linalg.norm(new - c0, axis=-1).max(axis=1)
        keep &= np.isfinite(new).all(axis=(1, 2)) & (shift <= max_shift_px)
        c = np.where(keep[:, None, None], new, c0)
    return c[0] if single else c


def detect(detector: cv2.aruco.ArucoDetector, image: np.ndarray,
           edge_refine: bool = False, edge_passes: int = 1) -> dict[int, np.ndarray]:
    """Detect tags in one frame (BGR or grey). Returns {id: corners [4, 2] pixels}.

    An id seen twice in one frame is ambiguous and dropped. ``edge_refine`` applies
    ``refine_corners_edges`` to each tag (``Detector`` passes its config's choice).
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return {}
    found: dict[int, np.ndarray] = {}
    seen: set[int] = set()
    for c, i in zip(corners, ids.ravel()):
        i = int(i)
        if i in seen:
            found.pop(i, None)
            continue
        seen.add(i)
        found[i] = np.asarray(c, float).reshape(4, 2)
    if edge_refine and found:
        keys = list(found)
        refined = refine_corners_edges(grey.astype(np.float32), np.stack([found[k] for k in keys]),
                                       edge_passes)
        found = dict(zip(keys, refined))
    return found


class Detector:
    """An ArucoDetector with the rest of a DetectorConfig (edge refinement) attached."""

    def __init__(self, cfg: DetectorConfig = DetectorConfig()):
        self.cfg = cfg
        self.aruco = make_detector(cfg)

    def __call__(self, image: np.ndarray) -> dict[int, np.ndarray]:
        """{id: corners [4, 2]} of one frame."""
        return detect(self.aruco, image, self.cfg.edge_refine, self.cfg.edge_passes)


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


def check_frame_count(path: str | Path, read: int, reported: float) -> None:
    """Compare the frames read from a video with the count its container reports
    (``cv2.CAP_PROP_FRAME_COUNT``).

    Raises ValueError for fewer frames than reported (a truncated or corrupt file); warns
    (RuntimeWarning) when the container reports no count (0, negative or NaN: completeness cannot
    be checked) or a count below the frames read (an estimate).
    """
    if not reported > 0:
        warnings.warn(f"video {path}: the container reports no frame count ({reported!r}); read "
                      f"{read} frames, cannot check that the video is complete", RuntimeWarning,
                      stacklevel=2)
    elif read < reported:
        raise ValueError(f"video {path}: read {read} frames but its container reports "
                         f"{reported:g}; the file is truncated or corrupt")
    elif read > reported:
        warnings.warn(f"video {path}: read {read} frames but its container reports only "
                      f"{reported:g}", RuntimeWarning, stacklevel=2)


def read_video(path: str | Path):
    """Yield the frames of a video file or of a folder of images (sorted by name), BGR uint8.

    A video file must give every frame its container reports (``check_frame_count``): after its
    last frame a truncated file raises ValueError naming the file, frames read and expected.
    """
    path = Path(path)
    if path.is_dir():
        files = _image_files(path)
        if not files:
            raise ValueError(f"{path}: folder holds no image files")
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"{p}: not a readable image")
            yield img
        return
    if not path.exists():
        raise FileNotFoundError(f"video {path} does not exist")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: cv2.VideoCapture could not open it")
    try:
        read = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            read += 1
            yield frame
        check_frame_count(path, read, cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()


def _image_files(folder: Path) -> list[Path]:
    """The image files of a folder, sorted by name."""
    return sorted(p for p in folder.iterdir()
                  if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"))


def video_frame_count(path: str | Path) -> int:
    """Frames of a video file as its container reports them (0 when it reports none), or the
    image files of a folder: what ``read_video`` is expected to yield."""
    path = Path(path)
    if path.is_dir():
        return len(_image_files(path))
    cap = cv2.VideoCapture(str(path))
    count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    cap.release()
    return int(count) if count and np.isfinite(count) and count > 0 else 0


def video_fps(path: str | Path, default: float = 25.0) -> float:
    """The frame rate stored in a video file (``default`` for an image folder or when absent)."""
    path = Path(path)
    if path.is_dir():
        return default
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return float(fps) if fps and np.isfinite(fps) and fps > 0 else default
