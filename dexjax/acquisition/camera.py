"""The camera: pinhole intrinsics and their calibration files, and reading its videos.

Intrinsics are OpenCV's (camera matrix in pixels, distortion coefficients); calibration files are
OpenCV YAML/XML (cv2.FileStorage) or JSON. Videos are a video file or a folder of images, read
as BGR uint8 frames.
"""

from __future__ import annotations

import dataclasses
import json
import re
import math
import warnings
from pathlib import Path

import cv2
import numpy as np

from dexjax.results import atomic_path, atomic_write_text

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
        if not all(math.isfinite(v) for v in self.dist):
            raise ValueError(f"CameraIntrinsics.dist is {self.dist!r}; expected finite "
                             "distortion coefficients")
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
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"camera calibration file {path} is not valid JSON: {e}") from None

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
    try:
        return CameraIntrinsics.from_arrays(k, d, int(np.ravel(w)[0]), int(np.ravel(h)[0]))
    except ValueError as e:
        raise ValueError(f"camera calibration file {path}: {e}") from None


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
# Videos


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
        check_frame_numbers(path, files)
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


def check_frame_numbers(folder: Path, files: list[Path]) -> None:
    """Refuse an image folder whose numbered frames have a gap (a missing image would shift
    every later frame by one frame period).

    The frame number is the last run of digits of each file's name (``frame_0012.png`` -> 12);
    a folder whose names are not all numbered that way is not checked.

    Raises:
        ValueError: naming the folder and the first missing frame numbers.
    """
    numbers = []
    for p in files:
        m = re.search(r"(\d+)\D*$", p.stem)
        if m is None:
            return
        numbers.append(int(m.group(1)))
    present = set(numbers)
    missing = [n for n in range(min(numbers), max(numbers) + 1) if n not in present]
    if missing:
        raise ValueError(f"{folder}: {len(missing)} frame(s) missing from the numbered images "
                         f"{min(numbers)}..{max(numbers)} (first {missing[:5]}); expected every "
                         "frame number (a gap would shift every later frame by one frame period)")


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
