"""The Rokoko Studio Live glove packet: limits, decoding a datagram into a GloveSample, encoding.

Shape letters: K = 21 keypoints (MANO order, dexjax.spaces.KEYPOINTS).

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
with the ``lz4`` package where it is installed (the ``glove`` extra), and rejected as
``compressed_unsupported`` where it is not. Nothing a datagram holds can exhaust the decoder
(the port may be open to the network): a payload over ``MAX_PAYLOAD_BYTES`` (after inflating) or
nested deeper than ``MAX_JSON_DEPTH`` is rejected before JSON parsing; numbers must be finite
and within ``MAX_ABS_POSITION_M`` / ``MAX_ABS_TIMESTAMP_S``; every rejection is a PacketError
naming its reason. The stream's clock and counts are dexjax.acquisition.glove_stream's, the
recording file dexjax.acquisition.glove_recording's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
from scipy.spatial.transform import Rotation

try:  # the 'glove' extra (lz4): Studio's compressed stream
    import lz4.frame as _lz4frame
except ImportError:  # pragma: no cover - depends on the environment
    _lz4frame = None

FINGER_NAMES = ("Thumb", "Index", "Middle", "Ring", "Little")
SEGMENTS = ("Proximal", "Medial", "Distal", "Tip")
BONES = ("Hand",) + tuple(f + s for f in FINGER_NAMES for s in SEGMENTS)  # 21, MANO order
LZ4_FRAME_MAGIC = b"\x04\x22\x4d\x18"
MAX_PAYLOAD_BYTES = 1 << 20  # a Studio frame of several actors is tens of kB
MAX_JSON_DEPTH = 32  # Rokoko v3 nests 7 levels (root, scene, actors, actor, body, bone, position)
MAX_ABS_POSITION_M = 1e3  # studio positions, metres
MAX_ABS_TIMESTAMP_S = 1e10  # scene timestamps, seconds (~300 years)
MAX_TIME_JUMP_S = 1.0  # farthest a sample's time may be from its neighbours' (files, stream)
# A JSON string (escapes included); an unterminated one runs to the end, so matching is linear.
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)
_DEPTH_STEP = np.zeros(256, np.int64)  # byte -> change of nesting depth
_DEPTH_STEP[[ord("["), ord("{")]], _DEPTH_STEP[[ord("]"), ord("}")]] = 1, -1


class PacketError(ValueError):
    """A datagram that is not a usable Rokoko frame.

    Attributes:
        reason: the PacketStats count it goes to (one of ``PacketStats.REASONS``,
            dexjax.acquisition.glove_stream); the message says what was wrong.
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
        buffer_bytes: the largest datagram read, bytes (a longer datagram is cut and then
            fails to parse).
        socket_buffer_bytes: the kernel receive buffer (SO_RCVBUF) asked for, bytes, so that a
            burst of datagrams waits instead of being dropped; the kernel may grant less (Linux:
            ``net.core.rmem_max``), and the size granted is in the stats.
    """

    host: str = "127.0.0.1"
    port: int = 14043
    side: str = "right"
    actor: str | None = None
    axes: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                                     (0.0, 0.0, 1.0))
    use_scene_timestamp: bool = True
    buffer_bytes: int = 65507
    socket_buffer_bytes: int = 4 * 1024 * 1024

    def __post_init__(self):
        if self.side not in ("right", "left"):
            raise ValueError(f"GloveConfig.side is {self.side!r}; expected 'right' or 'left'")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"GloveConfig.port is {self.port}; expected 0..65535")
        if not 1 <= self.socket_buffer_bytes <= 2**31 - 1:
            raise ValueError(f"GloveConfig.socket_buffer_bytes is {self.socket_buffer_bytes}; "
                             "expected 1..2**31-1")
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
