"""sSN LMDscandata encoder/decoder: round trips, chunking, corruption."""

import logging

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from arcs.errors import DecodeError, RecError
from arcs.io import cola, sick
from arcs.io.rec import RecWriter

KIND = "sick-lmdscandata"


def stream(s=20, b=541, seed=0, rssi_bits=8, t0=1_000_000, **kw):
    """S LMS111-like scans, back to back, and the values that went in."""
    rng = np.random.default_rng(seed)
    dist = rng.integers(0, 20000, (s, b), dtype=np.uint16)
    rssi = rng.integers(0, 1 << rssi_bits, (s, b))
    tc = np.arange(s) + 7
    t = t0 + np.arange(s) * 20000
    data = sick.encode_scans(
        telegram_counter=tc, scan_counter=tc + 3, time_since_startup_us=t,
        time_of_transmission_us=t + 1234, scan_freq_hz=50, meas_freq_hz=27000,
        start_angle_deg=-45, step_deg=0.5, dist1=dist, rssi1=rssi, rssi_bits=rssi_bits, **kw)
    return data, dist, rssi, tc, t


def write_rec(path, pieces, t0=10**18, dt=1000):
    with RecWriter(path, "lms", KIND, overwrite=True) as w:
        for i, p in enumerate(pieces):
            w.write(t0 + i * dt, p)
    return path


def chunked(data: bytes, cuts) -> list[bytes]:
    cuts = sorted({c for c in cuts if 0 < c < len(data)})
    edges = [0, *cuts, len(data)]
    return [data[a:b] for a, b in zip(edges[:-1], edges[1:], strict=True)]


def decode_bytes(data: bytes, pieces=None):
    pieces = pieces or [data]
    ends = np.cumsum([len(p) for p in pieces])
    t = 10**18 + np.arange(len(pieces)) * 1000
    return sick.decode_stream(b"".join(pieces), ends, t, [])


# ---------------------------------------------------------------------------


def test_round_trip_basic_8bit_rssi():
    data, dist, rssi, tc, t = stream()
    s = decode_bytes(data)
    assert len(s) == 20 and s.stats.scans == 20 and s.stats.telegrams == 20
    np.testing.assert_array_equal(s.ranges_mm, dist)
    assert s.ranges_mm.dtype == np.float64
    np.testing.assert_array_equal(s.rssi, rssi)
    assert s.rssi.dtype == np.float32 and s.rssi_bits == 8
    np.testing.assert_array_equal(s.telegram_counter, tc)
    np.testing.assert_array_equal(s.scan_counter, tc + 3)
    np.testing.assert_array_equal(s.device_time_us, t)
    np.testing.assert_array_equal(s.transmit_time_us, t + 1234)
    np.testing.assert_array_equal(s.scan, np.arange(20))
    assert np.all(s.scan_freq_hz == 50.0) and np.all(s.meas_freq_hz == 27000.0)
    assert np.all(s.start_angle_deg == -45.0) and np.all(s.step_deg == 0.5)
    assert np.all(s.n_beams == 541)
    np.testing.assert_allclose(s.angles_deg[0, [0, 540]], [-45.0, 225.0])
    assert s.encoders is None and s.position is None and s.device_name is None
    assert s.timestamp is None and s.events is None
    assert list(s.channels) == ["DIST1", "RSSI1"]
    assert s.channels["DIST1"] is s.ranges_mm


def test_round_trip_16bit_rssi_detail_scanner():
    data, dist, rssi, _, _ = stream(s=5, b=701, rssi_bits=16)
    s = decode_bytes(data)
    np.testing.assert_array_equal(s.ranges_mm, dist)
    np.testing.assert_array_equal(s.rssi, rssi)
    assert s.rssi_bits == 16
    assert s.rssi.max() > 255


def test_round_trip_every_block():
    rng = np.random.default_rng(5)
    S, B = 6, 181
    dist1 = rng.integers(0, 65536, (S, B))
    rssi1 = rng.integers(0, 256, (S, B))
    extra, expect = {}, {}
    for i in range(2, 6):
        v16 = rng.integers(0, 65536, (S, B))
        v8 = rng.integers(0, 256, (S, B))
        extra[f"DIST{i}"] = (v16, 2.0, 0.0, 16)
        extra[f"RSSI{i}"] = (v8, 0.5, 3.0, 8)
        expect[f"DIST{i}"] = v16 * 2.0
        expect[f"RSSI{i}"] = v8 * 0.5 + 3.0
    tc = np.arange(S) + 65530      # telegram counter wraps at 2**16
    t = np.arange(S) * 1000
    ev_time = np.arange(S) * 7 + 11
    data = sick.encode_scans(
        telegram_counter=tc, scan_counter=tc, time_since_startup_us=t,
        time_of_transmission_us=t + 5, scan_freq_hz=25, meas_freq_hz=15000,
        start_angle_deg=-5.0, step_deg=1.0 / 3, dist1=dist1, rssi1=rssi1, rssi_bits=8,
        dist_scale=1.0, dist_offset=0.0, device_number=7, serial_number=0xDEADBEEF,
        device_status=(0, 1), inputs=(1, 0), outputs=(0, 1),
        encoders=[(np.arange(S) * 100 + 2**32 - 250, 12), (5, np.arange(S))],
        device_name="LMS511 left", comment="ARCS test", extra_channels=extra,
        timestamp=(2026, 12, 14, 18, 30, np.arange(S), 999_999),
        events=("FDIN", 77, ev_time, 12.5), position=(1.0, 2.0, 3.5, 0.1, 0.2, 0.3, 3))
    s = decode_bytes(data)
    assert len(s) == S and s.stats.layouts == 1
    np.testing.assert_array_equal(s.ranges_mm, dist1)
    np.testing.assert_array_equal(s.rssi, rssi1)
    for name, v in expect.items():
        np.testing.assert_allclose(s.channels[name], v, rtol=0, atol=0)
    assert list(s.channels) == [f"DIST{i}" for i in range(1, 6)] + [f"RSSI{i}" for i in range(1, 6)]
    np.testing.assert_array_equal(s.telegram_counter, tc)        # unwrapped, not mod 2**16
    assert np.all(s.device_number == 7) and np.all(s.serial_number == 0xDEADBEEF)
    assert s.device_status.tolist()[0] == [0, 1]
    assert s.inputs.tolist()[0] == [1, 0] and s.outputs.tolist()[0] == [0, 1]
    assert s.encoders.shape == (S, 2, 2)
    np.testing.assert_array_equal(s.encoders[:, 0, 0], (np.arange(S) * 100 + 2**32 - 250) % 2**32)
    np.testing.assert_array_equal(s.encoders[:, 1, 1], np.arange(S))
    assert s.position["valid"].all()
    np.testing.assert_allclose(s.position["pose"][0], [1, 2, 3.5, 0.1, 0.2, 0.3], rtol=1e-7)
    assert np.all(s.position["rotation_type"] == 3)
    assert list(s.device_name) == ["LMS511 left"] * S
    assert list(s.comment) == ["ARCS test"] * S
    ts = s.timestamp
    assert ts["valid"].all()
    assert ts["fields"][2].tolist() == [2026, 12, 14, 18, 30, 2, 999_999]
    exp_us = (np.datetime64("2026-12-14T18:30:02.999999") - np.datetime64("1970-01-01")).astype(
        "timedelta64[us]").astype(np.int64)
    assert ts["us"][2] == exp_us
    ev = s.events
    assert ev["valid"].all() and list(ev["type"]) == ["FDIN"] * S
    np.testing.assert_array_equal(ev["time_us"], ev_time)
    assert np.all(ev["encoder"] == 77) and np.allclose(ev["angle_deg"], 12.5)
    np.testing.assert_allclose(s.step_deg, 0.3333)   # 1/10000 deg resolution


def test_scale_offset_and_no_echo():
    dist = np.array([[0, 10, 20, 0, 65535]])
    data = sick.encode_scans(
        telegram_counter=[1], scan_counter=[1], time_since_startup_us=[0],
        time_of_transmission_us=[0], scan_freq_hz=50, meas_freq_hz=27000,
        start_angle_deg=0, step_deg=1, dist1=dist, dist_scale=2.0, dist_offset=-3.0)
    s = decode_bytes(data)
    np.testing.assert_array_equal(s.ranges_mm[0], [0.0, 17.0, 37.0, 0.0, 65535 * 2.0 - 3.0])
    assert s.rssi is None and s.rssi_bits == 0


def test_encode_scan_single_equals_batch():
    data, dist, rssi, tc, t = stream(s=3)
    one = b"".join(sick.encode_scan(
        telegram_counter=int(tc[i]), scan_counter=int(tc[i]) + 3,
        time_since_startup_us=int(t[i]), time_of_transmission_us=int(t[i]) + 1234,
        scan_freq_hz=50, meas_freq_hz=27000, start_angle_deg=-45, step_deg=0.5,
        dist1=dist[i], rssi1=rssi[i]) for i in range(3))
    assert one == data


def test_encoder_rejects_out_of_range_values():
    with pytest.raises(ValueError, match="DIST1"):
        sick.encode_scan(telegram_counter=0, scan_counter=0, time_since_startup_us=0,
                         time_of_transmission_us=0, scan_freq_hz=50, meas_freq_hz=1,
                         start_angle_deg=0, step_deg=1, dist1=np.array([70000]))
    with pytest.raises(ValueError, match="RSSI1"):
        sick.encode_scan(telegram_counter=0, scan_counter=0, time_since_startup_us=0,
                         time_of_transmission_us=0, scan_freq_hz=50, meas_freq_hz=1,
                         start_angle_deg=0, step_deg=1, dist1=np.array([7]),
                         rssi1=np.array([256]), rssi_bits=8)


def test_mixed_layouts_pad_and_keep_order():
    a, da, _, _, _ = stream(s=3, b=541, seed=1)
    b, db, _, _, _ = stream(s=2, b=271, seed=2, t0=2_000_000, encoders=[(5, 6)])
    other = cola.frame(b"sSN LIDoutputstate \x00\x01\x00")
    data = a + other + b + a
    s = decode_bytes(data)
    assert len(s) == 8 and s.stats.layouts == 2
    assert s.ranges_mm.shape == (8, 541)
    assert s.n_beams.tolist() == [541] * 3 + [271] * 2 + [541] * 3
    np.testing.assert_array_equal(s.ranges_mm[3:5, :271], db)
    assert not s.ranges_mm[3:5, 271:].any()
    np.testing.assert_array_equal(s.ranges_mm[5:], da)
    assert s.encoders.shape == (8, 1, 2)
    assert s.encoders[3:5, 0].tolist() == [[5, 6], [5, 6]] and not s.encoders[:3].any()
    assert s.stats.skipped == {"sSN LIDoutputstate": 1}
    np.testing.assert_array_equal(s.scan, np.arange(8))


def test_other_telegrams_skipped_by_name():
    data, _, _, _, _ = stream(s=2)
    extra = (cola.frame(b"sAN SetAccessMode \x01") + cola.frame(b"sRA FirmwareVersion \x00\x05V1.0")
             + cola.frame(b"sEA LMDscandata \x01") + cola.frame(b"sAN SetAccessMode \x01"))
    s = decode_bytes(extra + data)
    assert len(s) == 2 and s.stats.telegrams == 6
    assert s.stats.skipped == {"sAN SetAccessMode": 2, "sRA FirmwareVersion": 1,
                               "sEA LMDscandata": 1}


def test_device_time_u32_wrap():
    t = 2**32 - 30000 + np.arange(5) * 20000      # crosses 2**32 between scans 1 and 2
    data = sick.encode_scans(
        telegram_counter=np.arange(5), scan_counter=np.arange(5), time_since_startup_us=t,
        time_of_transmission_us=t + 100, scan_freq_hz=50, meas_freq_hz=27000,
        start_angle_deg=-45, step_deg=0.5, dist1=np.ones((5, 3), int))
    s = decode_bytes(data)
    np.testing.assert_array_equal(s.device_time_us, t)
    assert s.device_time_us.dtype == np.int64
    assert np.all(np.diff(s.device_time_us) == 20000)
    assert s.stats.clock_wraps == 1
    np.testing.assert_array_equal(s.transmit_time_us, t + 100)


def test_host_time_is_record_of_last_byte(tmp_path):
    data, *_ = stream(s=3)
    n = len(data) // 3
    # record 0: scan 0 + half of scan 1; record 1: rest of 1 minus its last byte;
    # record 2: last byte of scan 1 and scan 2
    pieces = [data[:n + n // 2], data[n + n // 2:2 * n - 1], data[2 * n - 1:]]
    p = write_rec(tmp_path / "a.rec", pieces, t0=5000, dt=10)
    s = sick.read_sick(p)
    assert s.host_time_ns.tolist() == [5000, 5020, 5020]
    assert s.sensor == "lms"


# --- chunking and garbage (hypothesis) -------------------------------------

_DATA, _DIST, _RSSI, _TC, _T = stream(s=12, b=61, seed=3)
_REF = decode_bytes(_DATA)


def _same_scans(s, ref=_REF):
    assert len(s) == len(ref)
    np.testing.assert_array_equal(s.ranges_mm, ref.ranges_mm)
    np.testing.assert_array_equal(s.rssi, ref.rssi)
    np.testing.assert_array_equal(s.device_time_us, ref.device_time_us)
    np.testing.assert_array_equal(s.scan_counter, ref.scan_counter)
    np.testing.assert_array_equal(s.scan, ref.scan)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(0, len(_DATA)), max_size=40))
def test_any_chunking_gives_same_scans(cuts):
    s = decode_bytes(_DATA, chunked(_DATA, cuts))
    _same_scans(s)
    assert s.stats.garbage_bytes == 0 and s.stats.checksum_failures == 0


# Garbage is random bytes other than 0x02: a run of garbage that happens to
# hold a whole STX and a plausible length is an unrecoverable ambiguity of
# CoLa-B (a 1-in-256 XOR match), not something a framer can resolve.
_garbage = st.binary(max_size=40).map(lambda b: b.replace(b"\x02", b"\x07"))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_garbage, min_size=13, max_size=13), st.lists(st.integers(0, 2000), max_size=10))
def test_garbage_between_telegrams_gives_same_scans(garbage, cuts):
    n = len(_DATA) // 12
    tele = [_DATA[i * n:(i + 1) * n] for i in range(12)]
    data = garbage[0] + b"".join(t + g for t, g in zip(tele, garbage[1:], strict=True))
    s = decode_bytes(data, chunked(data, cuts))
    _same_scans(s)
    assert s.stats.garbage_bytes == sum(len(g) for g in garbage)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(1, len(_DATA) - 1), max_size=30), st.integers(1, 6))
def test_iter_sick_chunks_equal_read_sick(tmp_path_factory, cuts, chunk_scans):
    p = write_rec(tmp_path_factory.mktemp("it") / "s.rec", chunked(_DATA, cuts))
    parts = list(sick.iter_sick(p, chunk_scans=chunk_scans))
    assert sum(len(c) for c in parts) == 12
    cat = np.concatenate([c.ranges_mm for c in parts if len(c)])
    np.testing.assert_array_equal(cat, _REF.ranges_mm)
    np.testing.assert_array_equal(np.concatenate([c.scan for c in parts]), np.arange(12))
    ref = sick.read_sick(p)
    np.testing.assert_array_equal(np.concatenate([c.host_time_ns for c in parts]),
                                  ref.host_time_ns)


def test_iter_sick_continues_unwrapping_across_chunks(tmp_path):
    S = 300
    t = (2**32 - 3_000_000 + np.arange(S) * 20000) % 2**32
    tc = (65500 + np.arange(S)) % 65536
    data = sick.encode_scans(
        telegram_counter=tc, scan_counter=tc, time_since_startup_us=t,
        time_of_transmission_us=t, scan_freq_hz=50, meas_freq_hz=27000,
        start_angle_deg=-45, step_deg=0.5, dist1=np.ones((S, 541), int))
    n = len(data) // S
    p = write_rec(tmp_path / "w.rec", [data[i * n:(i + 1) * n] for i in range(S)])
    parts = list(sick.iter_sick(p, chunk_scans=16))
    # chunks are sized from the bytes per scan seen: 16 scans (+1 for the
    # record granularity) after the first
    assert all(len(c) in (16, 17) for c in parts[1:-1]) and len(parts) > 10
    dev = np.concatenate([c.device_time_us for c in parts])
    np.testing.assert_array_equal(np.diff(dev), 20000)
    assert dev[0] == 2**32 - 3_000_000
    np.testing.assert_array_equal(np.concatenate([c.telegram_counter for c in parts]),
                                  65500 + np.arange(S))
    assert sum(c.stats.clock_wraps for c in parts) == 1
    idx = sick.read_sick_index(p)
    np.testing.assert_array_equal(idx.device_time_us, dev)
    np.testing.assert_array_equal(idx.scan, np.arange(S))
    assert idx.stats.scans == S and idx.stats.clock_wraps == 1
    assert np.all(idx.n_beams == 541) and np.all(idx.scan_freq_hz == 50)


# --- one-byte corruption ----------------------------------------------------

N_SCANS = 5


@pytest.fixture
def five():
    data, *_ = stream(s=N_SCANS, b=101, seed=9)
    return bytearray(data), len(data) // N_SCANS


def test_corrupt_stx(five):
    data, n = five
    data[2 * n + 1] = 0x00
    s = decode_bytes(bytes(data))
    assert len(s) == N_SCANS - 1 and s.stats.garbage_bytes == n
    assert s.scan_counter.tolist() == [10, 11, 13, 14]


def test_corrupt_length(five):
    data, n = five
    data[2 * n + 6] ^= 0x01           # length + 256: past the next STX
    s = decode_bytes(bytes(data))
    assert len(s) == N_SCANS - 1
    assert s.stats.checksum_failures == 1
    assert s.scan_counter.tolist() == [10, 11, 13, 14]


@pytest.mark.parametrize("where", ["checksum", "body", "counter", "value"])
def test_corrupt_checksum_or_body(five, where):
    data, n = five
    off = {"checksum": 3 * n - 1, "body": 2 * n + 30, "counter": 2 * n + 34,
           "value": 2 * n + 100}[where]
    data[off] ^= 0x40
    s = decode_bytes(bytes(data))
    assert s.stats.checksum_failures == 1 and s.stats.garbage_bytes == 0
    assert s.scan_counter.tolist() == [10, 11, 13, 14]
    assert s.scan.tolist() == [0, 1, 2, 3]      # contract: counts decoded telegrams only


def test_malformed_with_good_checksum_dropped(five, caplog):
    data, n = five
    # n16 channel count 1 -> 2, checksum fixed: XOR passes, fields do not fit
    data[2 * n + 63] = 2
    data[3 * n - 1] ^= 1 ^ 2
    with caplog.at_level(logging.WARNING):
        s = decode_bytes(bytes(data))
    assert len(s) == N_SCANS - 1 and s.stats.malformed == 1
    assert "malformed" in caplog.text


def test_all_malformed_is_decode_error(five):
    data, n = five
    one = bytearray(data[:n])
    one[63] = 2
    one[-1] ^= 1 ^ 2
    with pytest.raises(DecodeError, match=r"x\.rec: sSN LMDscandata telegram #0 at byte 0"):
        sick.decode_stream(bytes(one), [n], [0], [], path="x.rec")


def test_record_crc_failure_drops_spanning_telegram(tmp_path, five):
    data, n = five
    pieces = chunked(bytes(data), [n // 2, n + n // 2, 2 * n + n // 2, 3 * n + n // 2])
    p = write_rec(tmp_path / "c.rec", pieces)
    raw = bytearray(p.read_bytes())
    # corrupt one payload byte of the third record (holds end of scan 1, start of 2)
    hdr = 12 + int.from_bytes(raw[8:12], "little")
    off = hdr + 3 * 16 + len(pieces[0]) + len(pieces[1]) + 10
    raw[off] ^= 0xFF
    p.write_bytes(bytes(raw))
    s = sick.read_sick(p)
    assert s.stats.crc_failures == 1
    assert s.scan_counter.tolist() == [10, 13, 14]    # scans 1 and 2 both touch that record
    assert s.stats.gap_dropped == 1                  # scan 1 spans the gap
    assert s.stats.checksum_failures == 0
    # the same through the streaming reader
    parts = list(sick.iter_sick(p, chunk_scans=1))
    assert np.concatenate([c.scan_counter for c in parts]).tolist() == [10, 13, 14]
    assert sum(c.stats.crc_failures for c in parts) == 1


def test_rec_magic_corrupt(tmp_path, five):
    data, _ = five
    p = write_rec(tmp_path / "m.rec", [bytes(data)])
    raw = bytearray(p.read_bytes())
    raw[0] ^= 0x20
    p.write_bytes(bytes(raw))
    with pytest.raises(RecError, match="not a .rec file"):
        sick.read_sick(p)
    with pytest.raises(RecError, match="not a .rec file"):
        list(sick.iter_sick(p))


def test_truncated_last_telegram(tmp_path, five, caplog):
    data, n = five
    p = write_rec(tmp_path / "t.rec", [bytes(data[:4 * n + 50])])
    with caplog.at_level(logging.WARNING):
        s = sick.read_sick(p)
    assert len(s) == 4 and s.stats.truncated_tail_bytes == 50
    parts = list(sick.iter_sick(p, chunk_scans=1))
    assert sum(len(c) for c in parts) == 4 and parts[-1].stats.truncated_tail_bytes == 50


def test_empty_stream():
    s = sick.decode_stream(b"", [], [], [])
    assert len(s) == 0 and s.ranges_mm.shape[0] == 0 and s.rssi is None


def test_index_agrees_with_full_decode_on_a_damaged_stream(tmp_path):
    a, *_ = stream(s=40, b=541, seed=4)
    b, *_ = stream(s=30, b=271, seed=5, t0=9_000_000, device_name="right")
    n = len(a) // 40
    bad = bytearray(a)
    bad[5 * n + 200] ^= 1                                 # checksum failure
    data = (cola.frame(b"sAN SetAccessMode \x01") + bytes(bad[:20 * n]) + b"junk" + b
            + bytes(bad[20 * n:]))
    p = write_rec(tmp_path / "d.rec", chunked(data, range(700, len(data), 1500)))
    full = sick.read_sick(p)
    idx = sick.read_sick_index(p)
    assert len(full) == len(idx) == 69
    for k in ("scan", "host_time_ns", "device_time_us", "transmit_time_us",
              "telegram_counter", "scan_counter", "scan_freq_hz", "n_beams"):
        np.testing.assert_array_equal(getattr(idx, k), getattr(full, k), err_msg=k)
    assert idx.stats.checksum_failures == full.stats.checksum_failures == 1
    assert idx.stats.garbage_bytes == full.stats.garbage_bytes == 4
    assert idx.stats.skipped == full.stats.skipped == {"sAN SetAccessMode": 1}
    assert full.stats.layouts == 2
    names = full.device_name
    assert names[:19].tolist() == [None] * 19 and names[19:49].tolist() == ["right"] * 30


# --- random layouts (hypothesis) -------------------------------------------

_ascii = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=20)


@st.composite
def _layouts(draw):
    s = draw(st.integers(1, 3))
    b = draw(st.integers(1, 40))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    names = draw(st.lists(st.sampled_from([f"DIST{i}" for i in range(2, 6)]
                                          + [f"RSSI{i}" for i in range(2, 6)]),
                          unique=True, max_size=8))
    extra = {}
    for n in names:
        bits = draw(st.sampled_from([8, 16]))
        extra[n] = (rng.integers(0, 1 << bits, (s, b)), float(draw(st.sampled_from([1.0, 0.5, 4.0]))),
                    float(draw(st.sampled_from([0.0, 2.0]))), bits)
    rbits = draw(st.sampled_from([0, 8, 16]))
    kw = dict(
        telegram_counter=np.arange(s), scan_counter=np.arange(s),
        time_since_startup_us=np.arange(s) * 40000, time_of_transmission_us=np.arange(s) * 40000 + 7,
        scan_freq_hz=25.0, meas_freq_hz=25.0 * b * 4, start_angle_deg=draw(st.sampled_from([-45.0, 0.0, 12.5])),
        step_deg=draw(st.sampled_from([0.25, 0.5, 1.0])), dist1=rng.integers(0, 65536, (s, b)),
        rssi1=None if rbits == 0 else rng.integers(0, 1 << rbits, (s, b)), rssi_bits=rbits or 8,
        encoders=[(rng.integers(0, 2**32, s), rng.integers(0, 2**16, s))
                  for _ in range(draw(st.integers(0, 3)))],
        device_name=draw(st.none() | _ascii), comment=draw(st.none() | _ascii),
        timestamp=draw(st.none() | st.just((2024, 2, 29, 23, 59, 58, 123456))),
        events=draw(st.none() | st.just(("FDIN", 5, 6, -7.5))),
        position=draw(st.none() | st.just((1.0, -2.0, 0.5, 0.0, 90.0, 180.0, 2))),
        extra_channels=extra)
    return kw


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_layouts(), min_size=1, max_size=4))
def test_random_layouts_round_trip(specs):
    data = b"".join(sick.encode_scans(**kw) for kw in specs)
    s = decode_bytes(data)
    assert len(s) == sum(len(kw["telegram_counter"]) for kw in specs)
    row = 0
    for kw in specs:
        n, b = kw["dist1"].shape
        sl = slice(row, row + n)
        np.testing.assert_array_equal(s.ranges_mm[sl, :b], kw["dist1"])
        assert not s.ranges_mm[sl, b:].any() and np.all(s.n_beams[sl] == b)
        if kw["rssi1"] is not None:
            np.testing.assert_array_equal(s.rssi[sl, :b], kw["rssi1"])
        elif s.rssi is not None:
            assert not s.rssi[sl].any()
        for name, (v, sc, off, _) in kw["extra_channels"].items():
            exp = v * sc + off
            if name.startswith("DIST"):
                exp = np.where(v == 0, 0.0, exp)
            np.testing.assert_array_equal(s.channels[name][sl, :b], exp)
        assert np.all(s.start_angle_deg[sl] == kw["start_angle_deg"])
        assert np.all(s.step_deg[sl] == kw["step_deg"])
        ne = len(kw["encoders"])
        for k, (pos, speed) in enumerate(kw["encoders"]):
            np.testing.assert_array_equal(s.encoders[sl, k, 0], pos)
            np.testing.assert_array_equal(s.encoders[sl, k, 1], speed)
        if s.encoders is not None:
            assert not s.encoders[sl, ne:].any()
        for attr, val in (("device_name", kw["device_name"]), ("comment", kw["comment"])):
            got = getattr(s, attr)
            assert (got is None and val is None) or list(got[sl]) == [val] * n
        assert (s.timestamp is not None and bool(s.timestamp["valid"][sl].all())) \
            or kw["timestamp"] is None
        if kw["timestamp"] is not None:
            assert s.timestamp["fields"][row].tolist() == list(kw["timestamp"])
        if kw["events"] is not None:
            assert s.events["valid"][sl].all() and np.all(s.events["angle_deg"][sl] == -7.5)
        elif s.events is not None:
            assert not s.events["valid"][sl].any()
        if kw["position"] is not None:
            np.testing.assert_array_equal(s.position["pose"][sl], [kw["position"][:6]] * n)
        elif s.position is not None:
            assert not s.position["valid"][sl].any()
        row += n
    np.testing.assert_array_equal(s.scan, np.arange(row))


def test_cola_a_stream_is_a_clear_error(caplog):
    ascii_scan = (b"\x02sSN LMDscandata 1 1 89A27F 0 0 343 347 27477BA9 2747813B 0 0 0 0 0 "
                  b"1388 168 0 1 DIST1 3F800000 00000000 FFF92230 1388 3 5D 50 56 0 0 0 0 1 "
                  b"7B2 1 1 2 37 22 D90A8 0\x03")
    with pytest.raises(DecodeError, match=r"a\.rec: no CoLa-B telegram .* CoLa-A"):
        sick.decode_stream(ascii_scan * 3, [3 * len(ascii_scan)], [0], [], path="a.rec")
    with caplog.at_level(logging.WARNING):
        s = sick.decode_stream(b"\x00" * 50, [50], [0], [], path="b.rec")
    assert len(s) == 0 and s.stats.garbage_bytes == 50 and "no CoLa-B telegram" in caplog.text


def _sparse_stream(path, s=40, b=61, seed=5):
    """Scans of which most hold no echo at all (a detail scanner outside
    structures), in two layouts (the second with a 16-bit RSSI), cut into
    records that do not follow the telegrams."""
    rng = np.random.default_rng(seed)
    dist = np.zeros((s, b), np.uint16)
    some = rng.random(s) < 0.3
    some[[0, 7]] = True
    dist[some] = rng.integers(0, 3000, (some.sum(), b))
    dist[7, :] = 0
    dist[7, 30] = 1200                     # one echo is enough
    tc = np.arange(s)
    t = 5_000_000 + tc * 2700
    half = s // 2
    parts = []
    for lo, hi, bits in ((0, half, 8), (half, s, 16)):
        parts.append(sick.encode_scans(
            telegram_counter=tc[lo:hi], scan_counter=tc[lo:hi], time_since_startup_us=t[lo:hi],
            time_of_transmission_us=t[lo:hi] + 500, scan_freq_hz=370, meas_freq_hz=259000,
            start_angle_deg=55, step_deg=0.1, dist1=dist[lo:hi], dist_scale=0.5,
            rssi1=rng.integers(0, 200, (hi - lo, b)), rssi_bits=bits))
    data = b"".join(parts)
    write_rec(path, chunked(data, range(333, len(data), 777)))
    return dist


@pytest.mark.parametrize("chunk_scans", [1, 5, 64])
def test_iter_sick_skip_empty_keeps_exactly_the_scans_with_an_echo(tmp_path, chunk_scans):
    dist = _sparse_stream(tmp_path / "d.rec")
    ref = sick.read_sick(tmp_path / "d.rec")
    keep = (dist != 0).any(axis=1)
    assert 0 < keep.sum() < len(ref)
    parts = list(sick.iter_sick(tmp_path / "d.rec", chunk_scans=chunk_scans, skip_empty=True))
    # every decoded scan is counted, kept or not, so a reader knows how far it is
    assert sum(p.stats.scans for p in parts) == len(ref)
    got = np.concatenate([p.scan for p in parts])
    np.testing.assert_array_equal(got, np.flatnonzero(keep))
    for name in ("host_time_ns", "device_time_us", "transmit_time_us", "telegram_counter",
                 "scan_counter", "scan_freq_hz", "start_angle_deg", "step_deg", "n_beams",
                 "serial_number"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in parts]),
                                      getattr(ref, name)[keep], err_msg=name)
    rows = np.concatenate([p.ranges_mm for p in parts])
    np.testing.assert_array_equal(rows, ref.ranges_mm[keep])
    np.testing.assert_array_equal(np.concatenate([p.rssi for p in parts]), ref.rssi[keep])
    for p in parts:
        assert p.channels["DIST1"] is p.ranges_mm
    assert max(p.rssi_bits for p in parts) == 16


def test_read_sick_index_memo_lets_iter_sick_skip_the_crc(tmp_path, monkeypatch):
    _sparse_stream(tmp_path / "d.rec")
    raw = bytearray((tmp_path / "d.rec").read_bytes())
    raw[-300] ^= 0x08                      # a record with a bad CRC near the end
    (tmp_path / "d.rec").write_bytes(bytes(raw))
    idx = sick.read_sick_index(tmp_path / "d.rec")
    assert idx.crc_memo is not None and idx.crc_memo.failures.size == 1
    ref = list(sick.iter_sick(tmp_path / "d.rec", chunk_scans=8))
    import arcs.io.rec as rec_mod
    monkeypatch.setattr(rec_mod.zlib, "crc32", lambda *a: pytest.fail("CRC computed again"))
    got = list(sick.iter_sick(tmp_path / "d.rec", chunk_scans=8, crc_memo=idx.crc_memo))
    np.testing.assert_array_equal(np.concatenate([p.scan for p in got]), idx.scan)
    np.testing.assert_array_equal(np.concatenate([p.ranges_mm for p in got]),
                                  np.concatenate([p.ranges_mm for p in ref]))
    assert sum(p.stats.crc_failures for p in got) == 1


def test_read_sick_index_hands_out_the_beams_it_reads(tmp_path):
    """on_chunk: one pass gives the index and every scan's beams."""
    dist = _sparse_stream(tmp_path / "d.rec")
    plain = sick.read_sick_index(tmp_path / "d.rec")
    seen = []
    idx = sick.read_sick_index(tmp_path / "d.rec", on_chunk=seen.append, chunk_scans=1)
    assert len(seen) > 3
    for name in ("scan", "host_time_ns", "device_time_us", "transmit_time_us", "telegram_counter",
                 "scan_counter", "scan_freq_hz", "n_beams"):
        np.testing.assert_array_equal(getattr(idx, name), getattr(plain, name), err_msg=name)
    assert idx.stats == plain.stats
    np.testing.assert_array_equal(np.concatenate([p.ranges_mm for p in seen]), dist * 0.5)
