"""AprilTag (tag36h11) detection with OpenCV's aruco module (OpenCV >= 4.7 API).

Detection gives each tag's four corners in pixels, in the order of
dexjax.acquisition.geometry.tag_object_points; an id seen twice in a frame is dropped. Corners
are refined by OpenCV (``DetectorConfig.refine``) and then, by default, by fitting the four
sides of the black square (``refine_corners_edges``).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

DICTIONARY = cv2.aruco.DICT_APRILTAG_36h11
_REFINE = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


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
