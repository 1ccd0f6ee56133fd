"""The live Rokoko Studio Live glove stream: a stateful datagram parser (its clock and its
counts), the UDP receiver, and recording / replaying the stream over UDP.

Each datagram is decoded by dexjax.acquisition.glove_packet into a GloveSample. Nothing a
datagram holds can stop the reader (the port may be open to the network): malformed packets and
out-of-order or repeated timestamps are skipped, and so is a timestamp that jumps away from the
stream's clock (``time_step``): one absurd timestamp never becomes the time later frames are
compared with. Every rejected datagram is counted under its reason in PacketStats; lz4-compressed
ones without the ``lz4`` package (the ``glove`` extra) also give one warning saying what to
install. Recordings are written in dexjax.acquisition.glove_recording's format.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

from scipy.spatial.transform import Rotation

from dexjax.acquisition.glove_packet import (
    MAX_TIME_JUMP_S,
    GloveConfig,
    GloveSample,
    PacketError,
    decode_datagram,
    encode_packet,
    packet_to_sample,
)
from dexjax.acquisition.glove_recording import GloveRecording, RecordingWriter

RESYNC_SAMPLES = 3  # stream: this many consecutive jumped samples that agree are a new clock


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

    Besides the parser's counts, a GloveReceiver fills in ``socket_buffer_bytes`` (the kernel
    receive buffer granted, SO_RCVBUF as the kernel reports it; Linux reports twice the bytes it
    keeps for data) and ``kernel_dropped``: datagrams the kernel dropped because that buffer was
    full (never ``received``), where the platform reports it (Linux, SO_RXQ_OVFL: the count
    comes with the next datagram queued, so drops after the last one received are not in it);
    None where it does not.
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
    socket_buffer_bytes: int = 0
    kernel_dropped: int | None = None

    @property
    def skipped(self) -> int:
        return self.received - self.accepted

    def count(self, reason: str) -> None:
        """Count one rejected datagram under ``reason`` (one of ``REASONS``)."""
        setattr(self, reason, getattr(self, reason) + 1)

    def rejected(self) -> dict[str, int]:
        """Rejected datagrams per reason."""
        return {r: getattr(self, r) for r in self.REASONS}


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


SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)


def check_host(host: str, port: int) -> None:
    """Raise ValueError naming ``host`` when it does not resolve to an IPv4 address."""
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"host {host!r} does not resolve to an IPv4 address ({e}); expected "
                         "an address such as 127.0.0.1 or 0.0.0.0, or a resolvable name") from None


class GloveReceiver:
    """A UDP socket bound to ``cfg.host:cfg.port`` feeding a GloveParser (a context manager).

    The socket asks for a ``cfg.socket_buffer_bytes`` kernel receive buffer and, on Linux, for
    the count of datagrams the kernel dropped (SO_RXQ_OVFL); both go into ``stats``.
    """

    def __init__(self, cfg: GloveConfig = GloveConfig()):
        self.cfg = cfg
        self.parser = GloveParser(cfg)
        check_host(cfg.host, cfg.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.socket_buffer_bytes)
        except OSError:  # the kernel keeps its default buffer
            pass
        self.parser.stats.socket_buffer_bytes = self.sock.getsockopt(socket.SOL_SOCKET,
                                                                     socket.SO_RCVBUF)
        self._drops_reported = False
        if SO_RXQ_OVFL is not None and hasattr(self.sock, "recvmsg"):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self._drops_reported = True
                self.parser.stats.kernel_dropped = 0
            except OSError:
                pass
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

    def _recv(self) -> bytes:
        """One datagram; with SO_RXQ_OVFL, the kernel's drop count (cumulative) into stats."""
        if not self._drops_reported:
            return self.sock.recv(self.cfg.buffer_bytes)
        data, ancdata, _, _ = self.sock.recvmsg(self.cfg.buffer_bytes, socket.CMSG_SPACE(4))
        for level, kind, value in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                self.parser.stats.kernel_dropped = int.from_bytes(value[:4], sys.byteorder)
        return data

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
                data = self._recv()
            except socket.timeout:
                if idle_s is not None:
                    return
                continue
            sample = self.parser.feed(data, time.monotonic())
            if sample is not None:
                count += 1
                yield sample


def record_udp(path: str | Path, cfg: GloveConfig = GloveConfig(), duration_s: float = 60.0,
               max_samples: int | None = None) -> PacketStats:
    """Listen on ``cfg.port`` and append every accepted sample to ``path`` (.jsonl).

    Raises:
        RecordingStopped: Ctrl-C, which is how a user stops a recording: ``path`` holds every
            sample accepted until then (closed as after ``duration_s``), and its ``stats``.
    """
    with GloveReceiver(cfg) as rx, RecordingWriter(path, {"side": cfg.side,
                                                          "port": cfg.port}) as w:
        try:
            for s in rx.samples(max_samples=max_samples, timeout_s=duration_s):
                w.write(s)
        except KeyboardInterrupt:
            stopped = True
        else:
            stopped = False
    if stopped:
        raise RecordingStopped(rx.stats)
    return rx.stats


class RecordingStopped(KeyboardInterrupt):
    """Ctrl-C during ``record_udp``; ``stats``: the PacketStats of the recording written."""

    def __init__(self, stats: PacketStats):
        super().__init__("recording stopped by Ctrl-C")
        self.stats = stats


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
