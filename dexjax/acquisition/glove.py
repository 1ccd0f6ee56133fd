"""The Rokoko Studio Live glove stream: UDP reader, parser, recording file and replay.

Shape letters: S glove samples, K = 21 keypoints (MANO order, dexjax.spaces.KEYPOINTS).

Packet format relied on (Rokoko Studio Live, JSON v3, one UDP datagram per frame; publicly
described by Rokoko's Studio Live plugins and users' readers)::

    {"version": ..., "fps": ...,
     "scene": {"timestamp": <seconds, float>,
               "actors": [{"name": <str>,
                           "body": {"rightHand": {"position": {"x","y","z"},
                                                  "rotation": {"x","y","z","w"}},
                                    "rightThumbProximal": {...}, ..., "rightLittleTip": {...},
                                    ...}}]}}

Only these fields are read: ``scene.timestamp`` (optional; the receive time is used without it),
``scene.actors[*].name`` (to pick an actor), and ``position`` (metres) of the 21 bones
``<side>Hand`` and ``<side><Finger><Proximal|Medial|Distal|Tip>`` (Finger in Thumb, Index,
Middle, Ring, Little), plus the ``rotation`` quaternion of ``<side>Hand``. Their order is MANO's
(wrist; thumb CMC, MCP, IP, tip; index MCP, PIP, DIP, tip; ...), FACTS.md 5. Keypoints leave this
module in the glove's hand frame: ``R_hand^T (p_bone - p_hand)`` after the optional axis change
``GloveConfig.axes`` (for a left-handed or Y-up studio frame; a reflection is allowed).

Studio can lz4-compress the stream: a datagram that starts with the LZ4 frame magic is inflated
with the ``lz4`` package where it is installed, and counted as ``compressed_unsupported`` (with
one warning saying what to install) where it is not. Nothing a datagram holds can stop the
reader (the port may be open to the network): a payload over ``MAX_PAYLOAD_BYTES`` (after
inflating) or nested deeper than ``MAX_JSON_DEPTH`` is rejected before JSON parsing;
numbers must be finite and within ``MAX_ABS_POSITION_M`` / ``MAX_ABS_TIMESTAMP_S``; malformed
packets (not UTF-8 JSON, missing bones) and out-of-order or repeated timestamps are skipped, and
so is a timestamp that jumps away from the stream's clock (``time_step``): one absurd timestamp
never becomes the time later frames are compared with. Every rejected datagram is counted under
its reason in PacketStats.

Recording file (``.jsonl``): a header line ``{"format": "dexjax-glove", "version": 1, ...}``,
then one line per sample ``{"t": seconds, "kp": [[x, y, z] * 21], "hand_pos": [3],
"hand_quat": [w, x, y, z]}``; lines are appended as they arrive, so a crash loses at most one line.
On load a malformed line (a truncated last line, a wrong shape, a non-finite value), a sample
whose time is implausibly far from its neighbours' (``time_outliers``) and one out of time order
are skipped, counted per reason and reported in one warning with their line numbers; the rest is
kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import socket
import time
import warnings
from pathlib import Path
from typing import ClassVar, Iterable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from dexjax.results import atomic_path

FINGER_NAMES = ("Thumb", "Index", "Middle", "Ring", "Little")
SEGMENTS = ("Proximal", "Medial", "Distal", "Tip")
BONES = ("Hand",) + tuple(f + s for f in FINGER_NAMES for s in SEGMENTS)  # 21, MANO order
LZ4_FRAME_MAGIC = b"\x04\x22\x4d\x18"
FORMAT = "dexjax-glove"
MAX_PAYLOAD_BYTES = 1 << 20  # a Studio frame of several actors is tens of kB
MAX_JSON_DEPTH = 32  # Rokoko v3 nests 7 levels (root, scene, actors, actor, body, bone, position)
MAX_ABS_POSITION_M = 1e3  # studio positions, metres
MAX_ABS_TIMESTAMP_S = 1e10  # scene timestamps, seconds (~300 years)
MAX_TIME_JUMP_S = 1.0  # farthest a sample's time may be from its neighbours' (files, stream)
RESYNC_SAMPLES = 3  # stream: this many consecutive jumped samples that agree are a new clock
# A JSON string (escapes included); an unterminated one runs to the end, so matching is linear.
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)
_DEPTH_STEP = np.zeros(256, np.int64)  # byte -> change of nesting depth
_DEPTH_STEP[[ord("["), ord("{")]], _DEPTH_STEP[[ord("]"), ord("}")]] = 1, -1

try:  # optional: Studio's compressed stream
    import lz4.frame as _lz4frame
except ImportError:  # pragma: no cover - depends on the environment
    _lz4frame = None


class PacketError(ValueError):
    """A datagram that is not a usable Rokoko frame.

    Attributes:
        reason: the PacketStats count it goes to (one of ``PacketStats.REASONS``); the message
            says what was wrong.
    """

    def __init__(self, message: str, reason: str = "malformed"):
        super().__init__(message)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class GloveConfig:
    """Where the stream comes from and how to read it.

    Attributes:
        host: address to bind (127.0.0.1 for a local Studio; 0.0.0.0 for the network).
        port: UDP port of Studio Live's custom JSON target (Studio's default 14043).
        side: "right" or "left" hand.
        actor: actor name to read; None takes the first actor that has the hand.
        axes: [3, 3] row-major change of axes applied to studio positions and rotations
            (p' = A p, R' = A R A^T). Identity keeps the studio frame.
        use_scene_timestamp: True times samples by ``scene.timestamp``; False by the receive time.
        buffer_bytes: receive buffer of the socket, bytes (a longer datagram is cut and then
            fails to parse).
    """

    host: str = "127.0.0.1"
    port: int = 14043
    side: str = "right"
    actor: str | None = None
    axes: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                                     (0.0, 0.0, 1.0))
    use_scene_timestamp: bool = True
    buffer_bytes: int = 65507

    def __post_init__(self):
        if self.side not in ("right", "left"):
            raise ValueError(f"GloveConfig.side is {self.side!r}; expected 'right' or 'left'")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"GloveConfig.port is {self.port}; expected 0..65535")
        a = np.asarray(self.axes, float)
        if a.shape != (3, 3) or not np.allclose(a @ a.T, np.eye(3), atol=1e-6):
            raise ValueError(f"GloveConfig.axes is {self.axes!r}; expected an orthogonal 3x3 "
                             "matrix")

    def bone_keys(self) -> tuple[str, ...]:
        return tuple(self.side + b for b in BONES)


@dataclasses.dataclass
class GloveSample:
    """One glove frame.

    Attributes:
        t: seconds (studio timestamp or receive time).
        keypoints: [21, 3] metres, glove hand frame, MANO order.
        hand_pos: [3] metres, studio frame (after ``axes``).
        hand_quat: [4] (w, x, y, z), studio <- hand.
    """

    t: float
    keypoints: np.ndarray
    hand_pos: np.ndarray
    hand_quat: np.ndarray


@dataclasses.dataclass
class PacketStats:
    """Counts of what the parser did with each datagram: every one received is either accepted
    or counted under exactly one reason of ``REASONS``.

    Reasons: ``oversized`` (payload over the byte limit), ``too_deep`` (nesting over the depth
    limit), ``malformed`` (not UTF-8 JSON, wrong structure, a non-number), ``bad_number``
    (non-finite or out of range), ``no_hand`` (no actor with the configured hand),
    ``compressed_unsupported`` (lz4 without the lz4 package), ``out_of_order`` (timestamp not
    after the last accepted one), ``time_jump`` (timestamp too far from the stream's clock,
    ``time_step``).
    """

    REASONS: ClassVar[tuple[str, ...]] = ("oversized", "too_deep", "malformed", "bad_number",
                                          "no_hand", "compressed_unsupported", "out_of_order",
                                          "time_jump")

    received: int = 0
    accepted: int = 0
    oversized: int = 0
    too_deep: int = 0
    malformed: int = 0
    bad_number: int = 0
    no_hand: int = 0
    compressed_unsupported: int = 0
    out_of_order: int = 0
    time_jump: int = 0

    @property
    def skipped(self) -> int:
        return self.received - self.accepted

    def count(self, reason: str) -> None:
        """Count one rejected datagram under ``reason`` (one of ``REASONS``)."""
        setattr(self, reason, getattr(self, reason) + 1)

    def rejected(self) -> dict[str, int]:
        """Rejected datagrams per reason."""
        return {r: getattr(self, r) for r in self.REASONS}


def json_depth(data: bytes) -> int:
    """Deepest nesting of ``[`` / ``{`` in UTF-8 JSON text ``data`` (brackets inside strings do
    not count), found without parsing: linear time, no recursion. On text that is not valid JSON
    it bounds the depth the parser reaches before it fails."""
    step = _DEPTH_STEP[np.frombuffer(_JSON_STRING.sub(b'""', data), np.uint8)]
    return int(np.cumsum(step).max(initial=0))


def parse_json(data: bytes, max_bytes: int = MAX_PAYLOAD_BYTES, max_depth: int = MAX_JSON_DEPTH,
               parse_int=float) -> object:
    """UTF-8 JSON bytes -> a Python object, refusing what could exhaust the parser.

    Size (``max_bytes``) and nesting depth (``max_depth``) are checked before parsing. Integers
    go through ``parse_int``: float by default, so a huge one becomes inf (never an int too big
    for a float). Raises PacketError (reasons ``oversized``, ``too_deep``, ``malformed``).
    """
    data = bytes(data)
    if len(data) > max_bytes:
        raise PacketError(f"payload of {len(data)} bytes; expected at most {max_bytes}",
                          "oversized")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise PacketError(f"not UTF-8: {e}") from e
    depth = json_depth(data)
    if depth > max_depth:
        raise PacketError(f"JSON nested {depth} levels deep; expected at most {max_depth}",
                          "too_deep")
    try:
        return json.loads(text, parse_int=parse_int)
    except ValueError as e:  # json.JSONDecodeError is one
        raise PacketError(f"not JSON: {e}") from e


def inflate_lz4(data: bytes, max_bytes: int = MAX_PAYLOAD_BYTES) -> bytes:
    """An lz4 frame -> its content, at most ``max_bytes`` of it (a small frame can inflate to
    gigabytes). Raises PacketError (``compressed_unsupported`` without the lz4 package,
    ``oversized``, ``malformed`` for a corrupt frame)."""
    if _lz4frame is None:
        raise PacketError("lz4-compressed and the lz4 package is not installed",
                          "compressed_unsupported")
    try:
        out = _lz4frame.LZ4FrameDecompressor().decompress(data, max_length=max_bytes + 1)
    except Exception as e:  # lz4 raises RuntimeError on corrupt frames
        raise PacketError(f"corrupt lz4 frame: {e}") from e
    if len(out) > max_bytes:
        raise PacketError(f"lz4 frame inflates to more than {max_bytes} bytes", "oversized")
    return out


def decode_datagram(data: bytes, max_bytes: int = MAX_PAYLOAD_BYTES,
                    max_depth: int = MAX_JSON_DEPTH) -> dict:
    """Bytes -> the packet's JSON object (inflating lz4 where possible), within ``max_bytes``
    (after inflating) and ``max_depth`` levels. Raises PacketError."""
    if data[:4] == LZ4_FRAME_MAGIC:
        data = inflate_lz4(data, max_bytes)
    obj = parse_json(data, max_bytes, max_depth)
    if not isinstance(obj, dict):
        raise PacketError(f"top level is a {type(obj).__name__}; expected an object")
    return obj


def _number(v, what: str, bound: float) -> float:
    """A JSON number -> float. Raises PacketError: ``malformed`` for a non-number (bools too),
    ``bad_number`` unless finite and within +-``bound``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PacketError(f"{what} is a {type(v).__name__}; expected a number")
    try:
        x = float(v)
    except OverflowError:  # a Python int beyond float range
        x = math.copysign(math.inf, v)
    if not abs(x) <= bound:  # NaN fails too
        raise PacketError(f"{what} is {x:.6g}; expected a finite number within +-{bound:g}",
                          "bad_number")
    return x


def _vec(node: dict, keys: str, what: str, bound: float) -> np.ndarray:
    """Fields ``keys`` of ``node`` -> [len(keys)] floats within +-``bound``. Raises PacketError."""
    missing = [k for k in keys if k not in node]
    if missing:
        raise PacketError(f"{what}: missing field(s) {', '.join(missing)}")
    return np.array([_number(node[k], f"{what}.{k}", bound) for k in keys])


def packet_to_sample(packet: dict, cfg: GloveConfig, recv_time: float) -> GloveSample:
    """A decoded packet -> GloveSample of the configured hand. Raises PacketError."""
    scene = packet.get("scene")
    if not isinstance(scene, dict) or not isinstance(scene.get("actors"), list):
        raise PacketError("no scene.actors list")
    keys = cfg.bone_keys()
    body = None
    for actor in scene["actors"]:
        if not isinstance(actor, dict) or not isinstance(actor.get("body"), dict):
            continue
        if cfg.actor is not None and actor.get("name") != cfg.actor:
            continue
        if keys[0] in actor["body"]:
            body = actor["body"]
            break
    if body is None:
        raise PacketError(f"no actor with a {keys[0]} bone", "no_hand")
    pos = np.empty((21, 3))
    for i, k in enumerate(keys):
        node = body.get(k)
        if not isinstance(node, dict) or not isinstance(node.get("position"), dict):
            raise PacketError(f"bone {k} missing")
        pos[i] = _vec(node["position"], "xyz", f"{k}.position", MAX_ABS_POSITION_M)
    if not isinstance(body[keys[0]].get("rotation"), dict):
        raise PacketError(f"bone {keys[0]} has no rotation")
    xyzw = _vec(body[keys[0]]["rotation"], "xyzw", keys[0] + ".rotation", 1.5)
    norm = np.linalg.norm(xyzw)
    if not 0.5 < norm < 1.5:
        raise PacketError(f"{keys[0]}.rotation has norm {norm:.3g}; expected a unit quaternion")
    a = np.asarray(cfg.axes, float)
    rot = a @ Rotation.from_quat(xyzw / norm).as_matrix() @ a.T
    pos = pos @ a.T
    t = recv_time
    if cfg.use_scene_timestamp and "timestamp" in scene:
        t = _number(scene["timestamp"], "scene.timestamp", MAX_ABS_TIMESTAMP_S)
    kp = (pos - pos[0]) @ rot  # rows: R^T (p - p_hand)
    quat = Rotation.from_matrix(rot).as_quat(scalar_first=True)
    return GloveSample(t, kp, pos[0], quat)


def time_step(dt: float, elapsed: float, max_jump_s: float = MAX_TIME_JUMP_S) -> str | None:
    """Whether a stream sample's time follows the last accepted one: None when it does, else the
    PacketStats reason.

    Args:
        dt: its time minus the last accepted sample's, seconds.
        elapsed: receive time since the last accepted sample, seconds (the scene clock cannot
            run ahead of it by more than ``max_jump_s``, however long the stream paused).
        max_jump_s: tolerance, seconds.

    Returns:
        None for 0 < dt <= elapsed + max_jump_s; ``"out_of_order"`` for a repeated or slightly
        late time (-max_jump_s <= dt <= 0); ``"time_jump"`` otherwise.
    """
    if 0 < dt <= elapsed + max_jump_s:
        return None
    return "out_of_order" if -max_jump_s <= dt <= 0 else "time_jump"


class GloveParser:
    """Stateful datagram parser: decodes, rejects out-of-order and jumped frames, keeps the counts.

    The clock (the last accepted sample's time and receive time) moves only with an accepted
    sample. A sample that jumps away from it (``time_step``) is rejected; ``resync`` such samples
    in a row that follow one another (a Studio restart, or a first datagram that was the outlier)
    become the new clock, and the last of them is accepted.
    """

    def __init__(self, cfg: GloveConfig = GloveConfig(), max_jump_s: float = MAX_TIME_JUMP_S,
                 resync: int = RESYNC_SAMPLES):
        if not max_jump_s > 0 or resync < 1:
            raise ValueError(f"max_jump_s = {max_jump_s}, resync = {resync}; expected a positive "
                             "tolerance in seconds and at least 1 sample")
        self.cfg = cfg
        self.max_jump_s = max_jump_s
        self.resync = resync
        self.stats = PacketStats()
        self._clock: tuple[float, float] | None = None  # (t, recv_time) last accepted
        self._jumped: list[tuple[float, float]] = []  # consecutive jumped samples that agree
        self._warned = False

    def _check_time(self, t: float, recv_time: float) -> str | None:
        """None to accept a sample at time ``t`` received at ``recv_time`` (seconds, moving the
        clock), else the reason it is rejected."""
        if self._clock is not None:
            reason = time_step(t - self._clock[0], recv_time - self._clock[1], self.max_jump_s)
            if reason == "out_of_order":
                return reason
            if reason == "time_jump":
                if self._jumped and time_step(t - self._jumped[-1][0],
                                              recv_time - self._jumped[-1][1],
                                              self.max_jump_s) is not None:
                    self._jumped = []
                self._jumped.append((t, recv_time))
                if len(self._jumped) < self.resync:
                    return reason
        self._clock, self._jumped = (t, recv_time), []
        return None

    def feed(self, data: bytes, recv_time: float | None = None) -> GloveSample | None:
        """One datagram received at ``recv_time`` (seconds, monotonic; now by default) -> a
        sample, or None (and a count) when it is skipped."""
        self.stats.received += 1
        recv_time = time.monotonic() if recv_time is None else recv_time
        try:
            sample = packet_to_sample(decode_datagram(data), self.cfg, recv_time)
        except PacketError as e:
            self.stats.count(e.reason)
            if e.reason == "compressed_unsupported" and not self._warned:
                warnings.warn("Rokoko packets are lz4-compressed but the 'lz4' package is not "
                              "installed: `pip install lz4`, or switch compression off in "
                              "Studio Live's custom target", RuntimeWarning, stacklevel=2)
                self._warned = True
            return None
        reason = self._check_time(sample.t, recv_time)
        if reason is not None:
            self.stats.count(reason)
            return None
        self.stats.accepted += 1
        return sample


class GloveReceiver:
    """A UDP socket bound to ``cfg.host:cfg.port`` feeding a GloveParser (a context manager)."""

    def __init__(self, cfg: GloveConfig = GloveConfig()):
        self.cfg = cfg
        self.parser = GloveParser(cfg)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((cfg.host, cfg.port))

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    @property
    def stats(self) -> PacketStats:
        return self.parser.stats

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "GloveReceiver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def samples(self, max_samples: int | None = None, timeout_s: float = 10.0,
                idle_s: float | None = None) -> Iterator[GloveSample]:
        """Yield accepted samples until ``max_samples``, ``timeout_s`` in all, or ``idle_s``
        without a datagram."""
        end = time.monotonic() + timeout_s
        count = 0
        while max_samples is None or count < max_samples:
            now = time.monotonic()
            if now >= end:
                return
            wait = end - now if idle_s is None else min(end - now, idle_s)
            self.sock.settimeout(max(wait, 1e-3))
            try:
                data = self.sock.recv(self.cfg.buffer_bytes)
            except socket.timeout:
                if idle_s is not None:
                    return
                continue
            sample = self.parser.feed(data, time.monotonic())
            if sample is not None:
                count += 1
                yield sample


# --------------------------------------------------------------------------------------------
# Encoding (synthetic streams and replay)


def encode_packet(t: float, positions: np.ndarray, hand_quat: np.ndarray, side: str = "right",
                  actor: str = "dexjax", compress: bool = False) -> bytes:
    """Build a Rokoko-format datagram.

    Args:
        t: scene timestamp, seconds.
        positions: [21, 3] metres, studio frame, MANO order (row 0 the hand).
        hand_quat: [4] (w, x, y, z) studio <- hand.
        compress: lz4-frame compress (needs the lz4 package).
    """
    positions = np.asarray(positions, float)
    if positions.shape != (21, 3):
        raise ValueError(f"positions has shape {positions.shape}; expected [21, 3]")
    w, x, y, z = (float(v) for v in hand_quat)
    body = {}
    for i, b in enumerate(BONES):
        rot = {"x": x, "y": y, "z": z, "w": w} if i == 0 else {"x": 0.0, "y": 0.0, "z": 0.0,
                                                               "w": 1.0}
        p = positions[i]
        body[side + b] = {"position": {"x": p[0], "y": p[1], "z": p[2]}, "rotation": rot}
    data = json.dumps({"version": "3,0", "fps": 60,
                       "scene": {"timestamp": float(t),
                                 "actors": [{"name": actor, "body": body}]}}).encode()
    if compress:
        if _lz4frame is None:
            raise RuntimeError("compress=True needs the 'lz4' package (pip install lz4)")
        data = _lz4frame.compress(data)
    return data


# --------------------------------------------------------------------------------------------
# Recording file


@dataclasses.dataclass
class GloveRecording:
    """A recorded glove stream.

    Attributes:
        times: [S] seconds, strictly increasing.
        keypoints: [S, 21, 3] metres, glove hand frame.
        hand_pos: [S, 3] metres; hand_quat: [S, 4] (w, x, y, z), studio frame.
        meta: header fields (side, port, stats, ...).
    """

    times: np.ndarray
    keypoints: np.ndarray
    hand_pos: np.ndarray
    hand_quat: np.ndarray
    meta: dict

    @classmethod
    def from_samples(cls, samples: Iterable[GloveSample], meta: dict | None = None):
        samples = list(samples)
        if not samples:
            raise ValueError("no glove samples")
        return cls(np.array([s.t for s in samples]), np.stack([s.keypoints for s in samples]),
                   np.stack([s.hand_pos for s in samples]),
                   np.stack([s.hand_quat for s in samples]), dict(meta or {}))

    def samples(self) -> Iterator[GloveSample]:
        for i in range(self.times.shape[0]):
            yield GloveSample(float(self.times[i]), self.keypoints[i], self.hand_pos[i],
                              self.hand_quat[i])


class RecordingWriter:
    """Appends samples to a .jsonl recording, one flushed line each."""

    def __init__(self, path: str | Path, meta: dict | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w")
        header = {"format": FORMAT, "version": 1, "keypoint_order": "MANO", "units": "m",
                  "frame": "glove hand", **(meta or {})}
        self._fh.write(json.dumps(header) + "\n")

    def write(self, s: GloveSample) -> None:
        line = {"t": s.t, "kp": np.round(s.keypoints, 7).tolist(),
                "hand_pos": np.round(s.hand_pos, 7).tolist(),
                "hand_quat": np.round(s.hand_quat, 9).tolist()}
        self._fh.write(json.dumps(line) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def save_recording(path: str | Path, rec: GloveRecording) -> Path:
    """Write a whole GloveRecording as .jsonl, atomically (dexjax.results.atomic_path)."""
    with atomic_path(path) as tmp, RecordingWriter(tmp, rec.meta) as w:
        for s in rec.samples():
            w.write(s)
    return Path(path)


_LINE_ARRAYS = {"kp": (21, 3), "hand_pos": (3,), "hand_quat": (4,)}


def sample_from_line(line: bytes) -> GloveSample:
    """One sample line of a recording -> GloveSample. Raises ValueError (PacketError for text
    that is not bounded JSON) naming the field that is missing, mis-shaped or not finite."""
    d = parse_json(line)
    if not isinstance(d, dict):
        raise ValueError(f"a JSON {type(d).__name__}; expected an object")
    missing = [k for k in ("t", *_LINE_ARRAYS) if k not in d]
    if missing:
        raise ValueError(f"missing field(s) {', '.join(missing)}")
    t = d["t"]
    if not isinstance(t, float) or not math.isfinite(t):
        raise ValueError(f"t is {t!r}; expected a finite number of seconds")
    arrays = {}
    for key, shape in _LINE_ARRAYS.items():
        try:
            a = np.asarray(d[key], float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{key} is not an array of numbers ({e})") from e
        if a.shape != shape:
            raise ValueError(f"{key} has shape {list(a.shape)}; expected {list(shape)}")
        if not np.isfinite(a).all():
            raise ValueError(f"{key} has non-finite values")
        arrays[key] = a
    return GloveSample(t, arrays["kp"], arrays["hand_pos"], arrays["hand_quat"])


def time_outliers(t: np.ndarray, max_jump_s: float = MAX_TIME_JUMP_S,
                  half_window: int = 5) -> np.ndarray:
    """[S] bool: samples whose time is more than ``max_jump_s`` from the median time of the
    ``2 * half_window + 1`` samples around them (a window shifted inside at the ends).

    Times in file order, seconds. A sorted stream is never flagged inside (the median of a
    centred window of sorted times is the sample's own), however long its gaps; a corrupt time
    (up to ``half_window`` in a row) is flagged without moving its neighbours' medians by more
    than ``half_window`` samples. Only a gap over ~``max_jump_s`` within ``half_window`` samples
    of either end can flag genuine samples there.
    """
    n = t.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    w = min(2 * half_window + 1, n if n % 2 else n - 1)  # odd: a median that is a sample
    start = np.clip(np.arange(n) - w // 2, 0, n - w)
    med = np.median(t[start[:, None] + np.arange(w)], axis=1)
    return np.abs(t - med) > max_jump_s


def increasing(t: np.ndarray) -> np.ndarray:
    """[S] bool: samples later than every sample before them (the others are out of order or
    repeated). Times in seconds."""
    before = np.maximum.accumulate(np.concatenate([[-np.inf], t]))[:-1]
    return t > before


def _skip_report(path: Path, n_lines: int, counts: dict[str, int],
                 reasons: dict[int, tuple[str, str]], shown: int = 10) -> str:
    """The warning for skipped lines: counts per reason and the first ``shown`` lines."""
    head = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
    lines = "; ".join(f"line {i}: {why}" for i, (_, why) in sorted(reasons.items())[:shown])
    more = f"; and {len(reasons) - shown} more" if len(reasons) > shown else ""
    return (f"glove recording {path}: skipped {len(reasons)} of {n_lines} sample lines ({head}): "
            f"{lines}{more}")


def load_recording(path: str | Path, max_jump_s: float = MAX_TIME_JUMP_S) -> GloveRecording:
    """Read a .jsonl recording, keeping every good sample.

    Skipped, each counted and listed (with its line number) in one RuntimeWarning: a
    ``malformed`` line (not JSON, e.g. a truncated last line; a missing, mis-shaped or
    non-finite field), a ``time_jump`` (its time more than ``max_jump_s`` seconds from its
    neighbours', ``time_outliers``), an ``out_of_order`` one (not later than an earlier sample).
    Blank lines are ignored. ``meta['skipped']`` holds the counts per reason and
    ``meta['skipped_lines']`` their sum.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"glove recording {path} does not exist")
    lines = path.read_bytes().splitlines()
    try:
        header = parse_json(lines[0], parse_int=int) if lines else {}
    except PacketError:
        header = {}
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{path}: first line is not a '{FORMAT}' header; not a glove recording")
    samples, numbers, reasons = [], [], {}  # reasons: line number -> (reason, message)
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            samples.append(sample_from_line(line))
            numbers.append(number)
        except ValueError as e:
            reasons[number] = ("malformed", str(e))
    t = np.array([s.t for s in samples])
    jump = time_outliers(t, max_jump_s)
    for i in np.flatnonzero(jump):
        reasons[numbers[i]] = ("time_jump", f"t = {t[i]:.6g} s is more than {max_jump_s:g} s "
                                            "from the median time of its neighbours")
    order = np.zeros(t.shape, bool)
    order[~jump] = increasing(t[~jump])
    for i in np.flatnonzero(~jump & ~order):
        reasons[numbers[i]] = ("out_of_order", f"t = {t[i]:.6g} s is not after the samples "
                                               "before it")
    kept = [s for s, ok in zip(samples, order) if ok]
    counts = {r: sum(1 for reason, _ in reasons.values() if reason == r)
              for r in ("malformed", "time_jump", "out_of_order")}
    report = _skip_report(path, len(lines) - 1, counts, reasons) if reasons else ""
    if not kept:
        raise ValueError(f"{path}: no valid samples. {report}")
    if reasons:
        warnings.warn(report, RuntimeWarning, stacklevel=2)
    return GloveRecording.from_samples(kept, {**header, "skipped": counts,
                                              "skipped_lines": len(reasons)})


def record_udp(path: str | Path, cfg: GloveConfig = GloveConfig(), duration_s: float = 60.0,
               max_samples: int | None = None) -> PacketStats:
    """Listen on ``cfg.port`` and append every accepted sample to ``path`` (.jsonl)."""
    with GloveReceiver(cfg) as rx, RecordingWriter(path, {"side": cfg.side,
                                                          "port": cfg.port}) as w:
        for s in rx.samples(max_samples=max_samples, timeout_s=duration_s):
            w.write(s)
        return rx.stats


def replay_udp(rec: GloveRecording, host: str = "127.0.0.1", port: int = 14043,
               speed: float = 1.0, side: str = "right") -> int:
    """Send a recording as Rokoko datagrams at its own timing / ``speed`` (inf: no waiting).

    Positions are rebuilt from the hand pose and the keypoints. Returns the number sent.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.monotonic()
    try:
        for i, s in enumerate(rec.samples()):
            if math.isfinite(speed):
                delay = (s.t - rec.times[0]) / speed - (time.monotonic() - start)
                if delay > 0:
                    time.sleep(delay)
            rot = Rotation.from_quat(s.hand_quat, scalar_first=True).as_matrix()
            world = s.hand_pos + s.keypoints @ rot.T
            sock.sendto(encode_packet(s.t, world, s.hand_quat, side), (host, port))
    finally:
        sock.close()
    return rec.times.shape[0]
