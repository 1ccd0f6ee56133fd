"""Rokoko glove stream: parser, loopback UDP reception with malformed packets, recording files."""

import json
import re
import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dexjax.acquisition import glove_packet as gp
from dexjax.acquisition import glove_recording as gr
from dexjax.acquisition import glove_stream as gs
from dexjax.acquisition.synthetic import hand_keypoints


def _frame(t, seed=0):
    """Studio-frame bone positions [21, 3] and hand quaternion of a hand at a random pose."""
    rng = np.random.default_rng(seed)
    kp = hand_keypoints(np.array([t]))[0]
    rot = Rotation.random(random_state=seed)
    pos = rng.normal(size=3)
    return kp, pos + kp @ rot.as_matrix().T, rot.as_quat(scalar_first=True)


def test_packet_round_trip_gives_wrist_frame_keypoints():
    kp, world, quat = _frame(0.3, seed=4)
    s = gs.GloveParser().feed(gp.encode_packet(1.25, world, quat), recv_time=99.0)
    assert s.t == 1.25
    np.testing.assert_allclose(s.keypoints, kp, atol=1e-9)
    np.testing.assert_allclose(s.hand_pos, world[0])
    assert abs(abs(np.dot(s.hand_quat, quat)) - 1) < 1e-9


def test_axes_change_left_handed_studio_frame():
    # A studio frame with z mirrored (left-handed): positions p_s = M p, rotations R_s = M R M.
    kp, world, quat = _frame(0.1, seed=5)
    m = np.diag([1.0, 1.0, -1.0])
    r = Rotation.from_quat(quat, scalar_first=True).as_matrix()
    r_studio = m @ r @ m
    q_studio = Rotation.from_matrix(r_studio).as_quat(scalar_first=True)
    packet = gp.encode_packet(0.0, world @ m.T, q_studio)
    s = gs.GloveParser(gp.GloveConfig(axes=tuple(map(tuple, m)))).feed(packet)
    np.testing.assert_allclose(s.keypoints, kp, atol=1e-9)
    np.testing.assert_allclose(s.hand_pos, world[0], atol=1e-12)


def _bad_packets(valid_packet: bytes) -> dict[str, list[bytes]]:
    obj = json.loads(valid_packet)
    missing = json.loads(valid_packet)
    del missing["scene"]["actors"][0]["body"]["rightIndexTip"]
    nan = json.loads(valid_packet)
    nan["scene"]["actors"][0]["body"]["rightRingMedial"]["position"]["x"] = float("nan")
    text = json.loads(valid_packet)
    text["scene"]["actors"][0]["body"]["rightHand"]["rotation"]["w"] = "one"
    left = json.loads(valid_packet)
    left["scene"]["actors"][0]["body"] = {k.replace("right", "left"): v for k, v in
                                          obj["scene"]["actors"][0]["body"].items()}
    return {
        "malformed": [b"\x00\xffgarbage", valid_packet[: len(valid_packet) // 2], b"[1, 2, 3]",
                      b'{"scene": 5}', json.dumps(missing).encode(), json.dumps(text).encode()],
        "bad_number": [json.dumps(nan).encode()],
        "compressed_unsupported": [gp.LZ4_FRAME_MAGIC + b"\x40\x70rest-of-a-frame"],
        "no_hand": [json.dumps(left).encode()],
    }


@pytest.mark.filterwarnings("ignore:Rokoko packets are lz4")
def test_loopback_udp_with_malformed_and_out_of_order_packets():
    n_valid = 12
    good = []
    for i in range(n_valid):
        _, world, quat = _frame(i / 60, seed=i)
        good.append((i / 60, gp.encode_packet(i / 60, world, quat)))
    bad = _bad_packets(good[0][1])
    if gp._lz4frame is not None:  # with lz4 installed that packet is a corrupt frame instead
        bad["malformed"] += bad.pop("compressed_unsupported")
    stream = []
    for i, (_, pkt) in enumerate(good):
        stream.append(pkt)
        if i == 5:
            stream.append(good[2][1])  # late: timestamp older than the last accepted
            stream.append(good[5][1])  # repeated timestamp
        if i % 3 == 1:
            for kind in bad.values():
                if kind:
                    stream.append(kind.pop())
    for kind in bad.values():
        stream.extend(kind)
    with gs.GloveReceiver(gp.GloveConfig(host="127.0.0.1", port=0)) as rx:
        rx.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for pkt in stream:
                tx.sendto(pkt, rx.address)
        finally:
            tx.close()
        got = list(rx.samples(max_samples=len(stream), timeout_s=5.0, idle_s=1.0))
        stats = rx.stats
    assert [s.t for s in got] == [t for t, _ in good]
    assert stats.received == len(stream)
    assert stats.accepted == n_valid
    assert stats.out_of_order == 2
    assert stats.malformed == 6 + (1 if gp._lz4frame is not None else 0)
    assert stats.bad_number == 1
    assert stats.no_hand == 1
    assert stats.compressed_unsupported == (0 if gp._lz4frame is not None else 1)


@pytest.mark.skipif(gp._lz4frame is None, reason="lz4 not installed")
def test_lz4_compressed_packets_are_inflated():
    kp, world, quat = _frame(0.2)
    s = gs.GloveParser().feed(gp.encode_packet(0.5, world, quat, compress=True))
    np.testing.assert_allclose(s.keypoints, kp, atol=1e-9)


def test_compressed_packet_without_lz4_warns_once_and_counts(monkeypatch):
    monkeypatch.setattr(gp, "_lz4frame", None)  # as on a machine without the lz4 package
    parser = gs.GloveParser()
    with pytest.warns(RuntimeWarning, match="pip install lz4"):
        assert parser.feed(gp.LZ4_FRAME_MAGIC + b"xx") is None
    parser.feed(gp.LZ4_FRAME_MAGIC + b"yy")
    assert parser.stats.compressed_unsupported == 2
    with pytest.raises(RuntimeError, match="lz4"):
        gp.encode_packet(0.0, np.zeros((21, 3)), np.array([1.0, 0, 0, 0]), compress=True)


def test_recording_round_trip_and_truncated_tail(tmp_path):
    t = np.arange(30) / 60.0
    samples = []
    for i, ti in enumerate(t):
        kp, world, quat = _frame(ti, seed=i)
        samples.append(gp.GloveSample(float(ti), kp, world[0], quat))
    rec = gr.GloveRecording.from_samples(samples, {"side": "right"})
    path = gr.save_recording(tmp_path / "g.jsonl", rec)
    with open(path, "a") as fh:
        fh.write('{"t": 9.0, "kp": [[0.1, 0.2')  # a crash mid-line
    with pytest.warns(RuntimeWarning, match="skipped 1 of 31 sample lines .*line 32: not JSON"):
        back = gr.load_recording(path)
    assert back.meta["skipped_lines"] == 1
    assert back.meta["skipped"] == {"malformed": 1, "time_jump": 0, "out_of_order": 0}
    np.testing.assert_allclose(back.times, t)
    np.testing.assert_allclose(back.keypoints, rec.keypoints, atol=1e-6)
    (tmp_path / "x.jsonl").write_text('{"format": "other"}\n')
    with pytest.raises(ValueError, match="not a glove recording"):
        gr.load_recording(tmp_path / "x.jsonl")


def test_replay_over_udp_reproduces_the_recording():
    samples = []
    for i in range(8):
        kp, world, quat = _frame(i / 30, seed=10 + i)
        samples.append(gp.GloveSample(i / 30, kp, world[0], quat))
    rec = gr.GloveRecording.from_samples(samples)
    with gs.GloveReceiver(gp.GloveConfig(port=0)) as rx:
        assert gs.replay_udp(rec, *rx.address, speed=float("inf")) == 8
        got = gr.GloveRecording.from_samples(rx.samples(max_samples=8, timeout_s=5.0, idle_s=1.0))
    np.testing.assert_allclose(got.keypoints, rec.keypoints, atol=1e-9)
    np.testing.assert_allclose(got.times, rec.times)


def test_config_validation():
    with pytest.raises(ValueError, match="side"):
        gp.GloveConfig(side="both")
    with pytest.raises(ValueError, match="orthogonal"):
        gp.GloveConfig(axes=((2.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)))
    with pytest.raises(ValueError, match=r"\[21, 3\]"):
        gp.encode_packet(0.0, np.zeros((20, 3)), np.array([1.0, 0, 0, 0]))


def test_record_udp_writes_a_loadable_recording(tmp_path):
    import threading
    import time

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    path = tmp_path / "live.jsonl"
    result = {}
    worker = threading.Thread(target=lambda: result.update(stats=gs.record_udp(
        path, gp.GloveConfig(port=port), duration_s=5.0, max_samples=5)))
    worker.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        i = 0
        while worker.is_alive() and i < 250:  # at most 5 s of sending
            _, world, quat = _frame(i / 50, seed=i)
            tx.sendto(gp.encode_packet(i / 50, world, quat), ("127.0.0.1", port))
            i += 1
            time.sleep(0.02)
    finally:
        tx.close()
        worker.join(timeout=6.0)
    assert result["stats"].accepted == 5
    rec = gr.load_recording(path)
    assert rec.times.shape == (5,) and rec.meta["port"] == port


# --------------------------------------------------------------------------------------------
# Hostile input: datagrams and recording files


def _packet_with(literal: str, *path: str) -> bytes:
    """A valid packet whose field at ``path`` (under the actor's body, or "timestamp") is the raw
    JSON text ``literal``."""
    _, world, quat = _frame(0.5, seed=3)
    obj = json.loads(gp.encode_packet(0.5, world, quat))
    node = obj["scene"] if path == ("timestamp",) else obj["scene"]["actors"][0]["body"]
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = "__LITERAL__"
    return json.dumps(obj).replace('"__LITERAL__"', literal).encode()


def test_crashing_datagrams_are_rejected_and_counted():
    big = gp.MAX_PAYLOAD_BYTES
    cases = {  # datagram -> the PacketStats reason it must be counted under
        b"[" * 60000: "too_deep",
        b'{"scene": ' * 40 + b"1" + b"}" * 40: "too_deep",
        _packet_with("9" * 400, "rightIndexTip", "position", "x"): "bad_number",
        _packet_with("-" + "9" * 400, "timestamp"): "bad_number",
        _packet_with("9" * 5000, "rightHand", "position", "y"): "bad_number",  # > int-str limit
        _packet_with("1e308", "rightRingDistal", "position", "z"): "bad_number",
        _packet_with("-Infinity", "rightHand", "rotation", "w"): "bad_number",
        _packet_with("NaN", "timestamp"): "bad_number",
        _packet_with("true", "rightHand", "position", "x"): "malformed",
        ('{"name": "' + "[" * 60000 + '"}').encode(): "malformed",  # brackets in a string
        _packet_with('"x"', "timestamp").decode().encode("utf-16"): "malformed",
        b" " * (big + 1): "oversized",
    }
    if gp._lz4frame is not None:  # a 4 kB frame that inflates past the limit
        cases[gp._lz4frame.compress(b"[" * (big + 10))] = "oversized"
    parser = gs.GloveParser()
    for data, reason in cases.items():
        with pytest.raises(gp.PacketError) as err:
            gp.packet_to_sample(gp.decode_datagram(data), gp.GloveConfig(), 0.0)
        assert err.value.reason == reason, (data[:60], str(err.value))
        assert parser.feed(data) is None
    assert parser.feed(_packet_with("0.25", "rightHand", "position", "x")) is not None
    want = {r: sum(1 for v in cases.values() if v == r) for r in gs.PacketStats.REASONS}
    assert parser.stats.rejected() == want
    assert parser.stats.accepted == 1 and parser.stats.skipped == len(cases)
    with pytest.raises(gp.PacketError, match="nested 60000 levels deep; expected at most 32"):
        gp.decode_datagram(b"[" * 60000)
    with pytest.raises(gp.PacketError, match=r"rightIndexTip.position.x is inf; expected a finite"):
        gp.packet_to_sample(gp.decode_datagram(_packet_with("9" * 400, "rightIndexTip",
                                                            "position", "x")), gp.GloveConfig(), 0)
    assert gp.json_depth(b'[{"a": "]]]}}[[", "b\\"[": [[1]]}]') == 4


def _free_port() -> int:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


def test_record_cli_survives_hostile_datagrams_and_prints_counts(tmp_path, capsys):
    import threading
    import time

    from dexjax.cli import main as cli_main

    port, path, result = _free_port(), tmp_path / "live.jsonl", {}
    worker = threading.Thread(target=lambda: result.update(rc=cli_main(
        ["record", "--listen-glove", str(path), "--port", str(port), "--seconds", "2"])))
    worker.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0

    def send_good():
        nonlocal sent
        _, world, quat = _frame(sent / 50, seed=sent)
        tx.sendto(gp.encode_packet(sent / 50, world, quat), ("127.0.0.1", port))
        sent += 1
        time.sleep(0.02)

    try:  # good packets until the recorder has written one (its socket is bound)
        while worker.is_alive() and sent < 100 and not (
                path.exists() and path.read_text().count("\n") >= 2):
            send_good()
        tx.sendto(b"[" * 60000, ("127.0.0.1", port))
        tx.sendto(_packet_with("9" * 400, "rightIndexTip", "position", "x"), ("127.0.0.1", port))
        for _ in range(5):
            send_good()
    finally:
        tx.close()
        worker.join(timeout=6.0)
    assert result.get("rc") == 0
    out = capsys.readouterr().out
    stats = json.loads(next(line for line in out.splitlines() if line.startswith("{")))
    assert stats["too_deep"] == 1 and stats["bad_number"] == 1
    assert stats["accepted"] >= 6
    assert gr.load_recording(path).times.shape == (stats["accepted"],)


def _saved_recording(tmp_path, n: int = 30):
    """A recording of n samples at 60 Hz, saved; returns it, its path and its lines (bytes)."""
    samples = []
    for i in range(n):
        kp, world, quat = _frame(i / 60, seed=i)
        samples.append(gp.GloveSample(i / 60, kp, world[0], quat))
    rec = gr.GloveRecording.from_samples(samples, {"side": "right"})
    path = gr.save_recording(tmp_path / "g.jsonl", rec)
    return rec, path, path.read_bytes().splitlines()


@pytest.mark.parametrize("rows, value", [((10,), 1e9), ((0,), 1e9), ((29,), -1e9),
                                         ((10, 11), 1e9), ((15,), 3.0)])
def test_recording_time_jump_is_skipped_and_the_rest_kept(tmp_path, rows, value):
    rec, path, lines = _saved_recording(tmp_path)
    for k, row in enumerate(rows):  # sample row is on file line row + 2
        d = json.loads(lines[row + 1])
        d["t"] = value + 0.01 * k
        lines[row + 1] = json.dumps(d).encode()
    path.write_bytes(b"\n".join(lines) + b"\n")
    with pytest.warns(RuntimeWarning, match=rf"time_jump {len(rows)}\): line {rows[0] + 2}: "
                                            + re.escape(f"t = {value:.6g} s is more than 1 s")):
        back = gr.load_recording(path)
    keep = ~np.isin(np.arange(30), rows)
    np.testing.assert_allclose(back.times, rec.times[keep])
    np.testing.assert_allclose(back.keypoints, rec.keypoints[keep], atol=1e-6)
    assert back.meta["skipped"] == {"malformed": 0, "time_jump": len(rows), "out_of_order": 0}


def _set(key, value):
    def edit(line: bytes) -> bytes:
        d = json.loads(line)
        d[key] = value(d[key])
        return json.dumps(d).encode()
    return edit


@pytest.mark.parametrize("edit, message", [
    (_set("hand_pos", lambda v: v[:2]), r"hand_pos has shape \[2\]; expected \[3\]"),
    (_set("kp", lambda v: v[:20]), r"kp has shape \[20, 3\]; expected \[21, 3\]"),
    (_set("t", lambda v: float("nan")), r"t is nan; expected a finite number of seconds"),
    (_set("t", lambda v: "soon"), r"t is 'soon'; expected a finite number of seconds"),
    (_set("hand_quat", lambda v: "quat"), r"hand_quat is not an array of numbers"),
    (lambda line: re.sub(rb'"kp": \[\[[^,]+', b'"kp": [[' + b"9" * 400, line),
     r"kp has non-finite values"),  # a 400-digit integer
    (lambda line: re.sub(rb'"kp": \[\[[^,]+', b'"kp": [[1e999', line),
     r"kp has non-finite values"),
    (lambda line: line.replace(b'"hand_quat"', b'"quat"'), r"missing field\(s\) hand_quat"),
    (lambda line: b"[" * 60000, r"JSON nested 60000 levels deep; expected at most 32"),
    (lambda line: b"[1, 2]", r"a JSON list; expected an object"),
    (lambda line: b"\xff\xfe" + line, r"not UTF-8"),
])
def test_recording_malformed_line_is_skipped_and_the_rest_kept(tmp_path, edit, message):
    rec, path, lines = _saved_recording(tmp_path)
    lines[5] = edit(lines[5])  # sample 4, file line 6
    path.write_bytes(b"\n".join(lines) + b"\n")
    with pytest.warns(RuntimeWarning, match=rf"skipped 1 of 30 sample lines \(malformed 1\): "
                                            rf"line 6: {message}"):
        back = gr.load_recording(path)
    keep = np.arange(30) != 4
    np.testing.assert_allclose(back.times, rec.times[keep])
    np.testing.assert_allclose(back.keypoints, rec.keypoints[keep], atol=1e-6)
    np.testing.assert_allclose(back.hand_pos, rec.hand_pos[keep], atol=1e-6)
    assert back.meta["skipped"] == {"malformed": 1, "time_jump": 0, "out_of_order": 0}
    assert back.meta["skipped_lines"] == 1


def test_recording_repeated_and_late_samples_are_counted(tmp_path):
    rec, path, lines = _saved_recording(tmp_path)
    lines.insert(8, lines[7])  # sample 6 twice (file lines 8, 9)
    lines.insert(20, lines[12])  # sample 10 again after sample 18
    path.write_bytes(b"\n".join(lines) + b"\n")
    with pytest.warns(RuntimeWarning, match=r"\(out_of_order 2\): line 9: t = 0.1 s is not "
                                            r"after.*; line 21: t = 0.166667 s"):
        back = gr.load_recording(path)
    np.testing.assert_allclose(back.times, rec.times)
    assert back.meta["skipped"] == {"malformed": 0, "time_jump": 0, "out_of_order": 2}


def test_time_outliers_flag_corrupt_times_not_gaps():
    t = np.concatenate([np.arange(50), 600 + np.arange(50), 6000 + np.arange(20)]) / 60
    assert not gr.time_outliers(t).any()  # gaps of 8.3 s and 90 s are not jumps
    bad = t.copy()
    rows = [0, 20, 21, 22, 49, 119]
    bad[rows] = [1e9, 1e9, 1e9 + 0.01, -3.0, 50.0, 0.0]
    np.testing.assert_array_equal(np.flatnonzero(gr.time_outliers(bad)), rows)
    assert not gr.time_outliers(np.array([0.0, 50.0])).any()  # too few to tell
    assert gr.time_outliers(np.zeros(0)).shape == (0,)
    np.testing.assert_array_equal(gr.increasing(np.array([0.0, 1, 1, 0.5, 2])),
                                  [True, True, False, False, True])


_STREAM = [gp.encode_packet(i / 60, *_frame(i / 60, seed=i)[1:]) for i in range(12)]


@settings(max_examples=25, deadline=None, database=None)
@given(st.integers(0, len(_STREAM) - 2),
       st.one_of(st.just(1e9), st.floats(2.3, 1e10), st.floats(-1e10, -1.01)))
def test_stream_one_absurd_timestamp_does_not_poison_the_clock(after, t_bad):
    # 12 frames at 60 Hz, received in real time; one datagram with an absurd scene timestamp
    # after frame `after`. Its time is > 1 s + the stream's 0.18 s from any good frame's.
    _, world, quat = _frame(0.5, seed=7)
    stream = [(i / 60 + 1000.0, pkt) for i, pkt in enumerate(_STREAM)]
    stream.insert(after + 1, (stream[after][0] + 1e-3, gp.encode_packet(t_bad, world, quat)))
    parser = gs.GloveParser()
    got = [parser.feed(pkt, recv_time=recv) for recv, pkt in stream]
    assert [s.t for s in got if s is not None] == [i / 60 for i in range(len(_STREAM))]
    assert got[after + 1] is None
    assert parser.stats.time_jump == 1 and parser.stats.skipped == 1


def test_stream_clock_restarts_after_consecutive_agreeing_jumps():
    _, world, quat = _frame(0.5, seed=7)
    parser = gs.GloveParser()
    # The first datagram is the outlier: nothing to compare it with, so it is accepted; the good
    # stream is then a time jump until RESYNC_SAMPLES (3) agreeing samples restart the clock.
    times = [1e9, 0.0, 1 / 60, 2 / 60, 3 / 60]
    got = [parser.feed(gp.encode_packet(t, world, quat), recv_time=100.0 + i / 60)
           for i, t in enumerate(times)]
    assert [s is not None for s in got] == [True, False, False, True, True]
    assert parser.stats.time_jump == 2
    # A long pause: the scene clock moves with the receive clock, so it is no jump.
    assert parser.feed(gp.encode_packet(600.0, world, quat), recv_time=700.0) is not None
    assert gs.time_step(0.5, 0.0) is None and gs.time_step(0.0, 1.0) == "out_of_order"
    assert gs.time_step(-1.5, 0.0) == "time_jump" and gs.time_step(3.1, 2.0) == "time_jump"
    with pytest.raises(ValueError, match="max_jump_s = 0"):
        gs.GloveParser(max_jump_s=0)


# --------------------------------------------------------------------------------------------
# Fuzz: nothing a datagram holds raises anything but PacketError, and every one is counted

_JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers(-10**400, 10**400) | st.text(max_size=8),
    lambda inner: (st.lists(inner, max_size=4)
                   | st.dictionaries(st.sampled_from(["scene", "actors", "body", "rightHand",
                                                      "position", "x", "timestamp", "name"])
                                     | st.text(max_size=6), inner, max_size=4)),
    max_leaves=20)


def _leaf_paths(node, prefix=()):
    """Every key path of a nested dict/list JSON object."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in items:
        yield prefix + (k,)
        if isinstance(v, (dict, list)):
            yield from _leaf_paths(v, prefix + (k,))


@st.composite
def _mutated_packets(draw) -> bytes:
    """A valid packet with one field (at any depth) replaced by random JSON."""
    _, world, quat = _frame(0.1, seed=draw(st.integers(0, 3)))
    obj = json.loads(gp.encode_packet(draw(st.floats(-1e3, 1e3)), world, quat))
    paths = list(_leaf_paths(obj))
    path = paths[draw(st.integers(0, len(paths) - 1))]
    node = obj
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = draw(_JSON_VALUES)
    return json.dumps(obj).encode()


_DATAGRAMS = st.one_of(
    st.binary(max_size=300),
    _JSON_VALUES.map(lambda v: json.dumps(v).encode()),
    _mutated_packets(),
    st.integers(1, 3000).map(lambda n: b"[" * n + b"]" * n),
    st.integers(1, 3000).map(lambda n: b'{"a":' * n + b"0" + b"}" * n),
    st.integers(300, 6000).map(lambda n: _packet_with("9" * n, "rightHand", "position", "z")),
    st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-0.0"]).map(
        lambda v: _packet_with(v, "timestamp")),
    st.binary(max_size=60).map(lambda b: gp.LZ4_FRAME_MAGIC + b),
)


@settings(max_examples=200, deadline=None, database=None)
@given(st.lists(_DATAGRAMS, min_size=1, max_size=4))
def test_fuzz_parser_raises_only_packet_error_and_counts_every_datagram(datagrams):
    import warnings

    parser = gs.GloveParser()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow or other warning either
        for data in datagrams:
            try:
                gp.packet_to_sample(gp.decode_datagram(data), gp.GloveConfig(), 0.0)
            except gp.PacketError as e:
                assert e.reason in gs.PacketStats.REASONS
            sample = parser.feed(data, recv_time=0.0)
            assert sample is None or np.isfinite(sample.keypoints).all()
    stats = parser.stats
    assert stats.received == len(datagrams)
    assert stats.accepted + sum(stats.rejected().values()) == stats.received


def test_L8_glove_socket_asks_for_a_large_receive_buffer():
    """L8: the receiver asks the kernel for a 4 MiB receive buffer (a burst waits instead of
    being dropped) and reports the size granted, on a real local UDP socket."""
    plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    default = plain.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    plain.close()
    cfg = gp.GloveConfig(host="127.0.0.1", port=0)
    assert cfg.socket_buffer_bytes == 4 * 1024 * 1024
    with gs.GloveReceiver(cfg) as rx:
        granted = rx.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert rx.stats.socket_buffer_bytes == granted > 0
        try:
            rmem_max = int(open("/proc/sys/net/core/rmem_max").read())
        except OSError:
            rmem_max = None
        if rmem_max is not None:  # Linux grants min(asked, rmem_max), reported doubled
            assert granted >= min(cfg.socket_buffer_bytes, rmem_max)
            assert granted > default or min(cfg.socket_buffer_bytes, rmem_max) <= default // 2


def test_L8_kernel_drops_are_counted_in_the_stats():
    """L8: a burst beyond a small receive buffer: what the kernel dropped is in the stats where
    the platform reports it (Linux: SO_RXQ_OVFL), and None (said so) where it does not."""
    with gs.GloveReceiver(gp.GloveConfig(host="127.0.0.1", port=0,
                                         socket_buffer_bytes=1)) as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for _ in range(300):
                tx.sendto(b"x" * 1000, rx.address)
            list(rx.samples(timeout_s=2.0, idle_s=0.05))
            tx.sendto(b"x", rx.address)  # the count comes with the next datagram queued
            list(rx.samples(timeout_s=2.0, idle_s=0.05))
        finally:
            tx.close()
        stats = rx.stats
    if gs.SO_RXQ_OVFL is None:
        assert stats.kernel_dropped is None
    else:
        assert stats.kernel_dropped > 0 and stats.received + stats.kernel_dropped == 301
