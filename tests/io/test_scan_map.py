"""iter_sick(skip_empty=True, index=): the scans with an echo read from where
the index pass found them (ScanMap) must equal the full reading, scan for
scan and field for field, whatever the stream met (CRC-bad records, bad
checksums, garbage, other telegrams, a truncated tail)."""

import dataclasses
import json
import os
import struct

import numpy as np
import pytest

from arcs.io import cola, sick
from arcs.io.rec import RecWriter
from arcs.pipeline.process import _ss_concat

KIND = "sick-lmdscandata"


def _read_both(path, chunk_scans=64, on_chunk=None):
    idx = sick.read_sick_index(path, on_chunk=on_chunk, chunk_scans=chunk_scans)
    old = list(sick.iter_sick(path, chunk_scans, skip_empty=True, crc_memo=idx.crc_memo))
    new = list(sick.iter_sick(path, chunk_scans, skip_empty=True, crc_memo=idx.crc_memo, index=idx))
    return idx, old, new


def _assert_same(old, new):
    a = _ss_concat([p for p in old if len(p)])
    b = _ss_concat([p for p in new if len(p)])
    for f in dataclasses.fields(sick.ScanSet):
        if f.name == "stats":
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.shape == vb.shape, f.name
            if va.dtype == object:
                assert va.tolist() == vb.tolist(), f.name
            else:
                np.testing.assert_array_equal(va, vb, err_msg=f.name)
        elif isinstance(va, dict):
            assert va.keys() == vb.keys(), f.name
            for k in va:
                assert va[k].dtype == vb[k].dtype, (f.name, k)
                if va[k].dtype == object:
                    assert va[k].tolist() == vb[k].tolist(), (f.name, k)
                else:
                    np.testing.assert_array_equal(va[k], vb[k], err_msg=f"{f.name}.{k}")
        else:
            assert va == vb, f.name
    sa, sb = sick.SickStats(), sick.SickStats()
    for p in old:
        sa.add(p.stats)
    for p in new:
        sb.add(p.stats)
    assert sa == sb


def _no_full_decode(monkeypatch):
    """Make the full reading fail, so a test sees the map path was taken."""
    def boom(*a, **k):
        raise AssertionError("full decode used")
        yield

    monkeypatch.setattr(sick, "_iter_decoded", boom)


def _stream(s, seed, empty_every=3, b=301):
    rng = np.random.default_rng(seed)
    dist = rng.integers(0, 20000, (s, b), dtype=np.uint16)
    dist[::empty_every] = 0                      # scans without any echo
    dist[1::7, : b // 2] = 0                     # half-empty scans keep their echo
    tc = np.arange(s) + 65000                    # counters wrap across 2**16
    t = 2**32 - 500_000 + np.arange(s) * 20000   # and the clock across 2**32
    return sick.encode_scans(
        telegram_counter=tc, scan_counter=tc + 3, time_since_startup_us=t,
        time_of_transmission_us=t + 1234, scan_freq_hz=50, meas_freq_hz=27000,
        start_angle_deg=-45, step_deg=0.5, dist1=dist, dist_offset=3.0,
        rssi1=rng.integers(0, 256, (s, b)), timestamp=(2024, 5, 6, 7, 8, 9, np.arange(s)),
        device_name="lms", return_offsets=True)


def _write(path, data: bytes, rng, bad_crc=(), tail=False):
    """Records of random sizes; the payload of the records ``bad_crc`` is
    damaged after its CRC was computed; ``tail`` adds a truncated record."""
    cuts = np.sort(rng.choice(np.arange(1, len(data)), len(data) // 900, replace=False))
    edges = [0, *cuts.tolist(), len(data)]
    pieces = [data[a:b] for a, b in zip(edges[:-1], edges[1:], strict=True)]
    with RecWriter(path, "lms", KIND, overwrite=True) as w:
        offs = []
        for i, p in enumerate(pieces):
            offs.append(w._f.tell())
            w.write(10**18 + i * 10**6, p)
    raw = bytearray(path.read_bytes())
    for k in bad_crc:
        o = offs[k] + 16 + len(pieces[k]) // 2
        raw[o] ^= 0x5A
    if tail:
        raw += struct.pack("<qII", 10**18 + len(pieces) * 10**6, 5000, 0) + b"\x02" * 100
    path.write_bytes(bytes(raw))
    return path


def test_map_read_equals_full_read_on_a_damaged_stream(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    data, offs = _stream(400, 1)
    data = bytearray(data)
    # a bad checksum (body byte of scan 10), garbage and another telegram between scans
    data[int(offs[10]) + 100] ^= 0xFF
    ins = cola.frame(b"sAN SetAccessMode \x01")
    data = bytes(data[:offs[50]]) + b"\x00\x07garbage" + ins + bytes(data[offs[50]:])
    path = _write(tmp_path / "d.rec", data, rng, bad_crc=(40, 41, 200), tail=True)
    idx, old, new = _read_both(path)
    assert idx.stats.checksum_failures == 1 and idx.stats.crc_failures == 3
    assert idx.stats.garbage_bytes > 0 and idx.stats.skipped
    assert 0 < idx.scan_map.echo.sum() < len(idx)
    _assert_same(old, new)
    # scans handed out are exactly those with an echo, by their index
    kept = np.concatenate([p.scan for p in new])
    np.testing.assert_array_equal(kept, idx.scan[idx.scan_map.echo])
    assert sum(p.stats.scans for p in new) == len(idx)
    _no_full_decode(monkeypatch)
    assert len(list(sick.iter_sick(path, 64, skip_empty=True, index=idx))) == len(new)


def test_map_of_an_index_that_decodes_the_beams(tmp_path):
    """The profile scanner's index pass hands every chunk with its beams to
    on_chunk: its map is the same as the index-only one."""
    data, _ = _stream(150, 8)
    path = _write(tmp_path / "p.rec", data, np.random.default_rng(8), bad_crc=(20,))
    seen = []
    idx, old, new = _read_both(path, 32, on_chunk=seen.append)
    assert sum(len(p) for p in seen) == len(idx)
    ref = sick.read_sick_index(path).scan_map
    for f in dataclasses.fields(sick.ScanMap):
        a, b = getattr(idx.scan_map, f.name), getattr(ref, f.name)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, f.name
    _assert_same(old, new)


@pytest.mark.parametrize("chunk_scans", [1, 7, 4096])
def test_map_read_any_chunking(tmp_path, chunk_scans):
    data, _ = _stream(120, 2, empty_every=2)
    path = _write(tmp_path / "c.rec", data, np.random.default_rng(chunk_scans))
    idx = sick.read_sick_index(path)
    full = list(sick.iter_sick(path, 4096, skip_empty=True))
    _assert_same(full, list(sick.iter_sick(path, chunk_scans, skip_empty=True, index=idx)))


def test_echo_flag_is_any_dist1_value(tmp_path):
    data, _ = _stream(90, 3)
    path = _write(tmp_path / "e.rec", data, np.random.default_rng(0))
    idx = sick.read_sick_index(path)
    full = sick.read_sick(path)
    np.testing.assert_array_equal(idx.scan_map.echo, (full.ranges_mm != 0).any(axis=1))


def test_changed_file_or_two_layouts_read_in_full(tmp_path, monkeypatch):
    data, _ = _stream(60, 5)
    path = _write(tmp_path / "m.rec", data, np.random.default_rng(1))
    idx = sick.read_sick_index(path)
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    full = list(sick.iter_sick(path, 16, skip_empty=True))
    _assert_same(full, list(sick.iter_sick(path, 16, skip_empty=True, index=idx)))
    # the map is not used for a file that changed since the index
    _no_full_decode(monkeypatch)
    with pytest.raises(AssertionError, match="full decode"):
        list(sick.iter_sick(path, 16, skip_empty=True, index=idx))
    monkeypatch.undo()
    # two layouts (beam counts) in one file: the full reading (its chunk widths)
    d2, _ = _stream(30, 6, b=151)
    path2 = _write(tmp_path / "two.rec", data + d2, np.random.default_rng(2))
    idx2 = sick.read_sick_index(path2)
    assert len(idx2.scan_map.layouts) == 2
    _no_full_decode(monkeypatch)
    with pytest.raises(AssertionError, match="full decode"):
        list(sick.iter_sick(path2, 16, skip_empty=True, index=idx2))


@pytest.mark.parametrize("name", ["lms4000", "lms111"])
def test_map_read_equals_full_read_on_the_sample(sample_session, name):
    idx, old, new = _read_both(sample_session / f"{name}.rec", 256)
    assert idx.scan_map is not None
    _assert_same(old, new)


def test_map_read_equals_full_read_on_the_real_lms111(real_dir, tmp_path):
    entries = json.loads((real_dir / "sick-lms111-20210302.pcapng.json").read_text())
    path = tmp_path / "real.rec"
    scanner = False
    with RecWriter(path, "lms111", KIND) as w:
        for e in entries:
            tcp = e["_source"]["layers"]["tcp"]
            p = bytes.fromhex(tcp["tcp.payload"].replace(":", ""))
            if p[:4] == b"\x02\x02\x02\x02":
                scanner = p[8:11] in (b"sAN", b"sRA", b"sWA", b"sEA", b"sSN")
            if scanner:
                w.write(10**18 + round(float(tcp["Timestamps"]["tcp.time_relative"]) * 1e9), p)
    idx, old, new = _read_both(path, 50)
    assert len(idx) == 175 and idx.stats.skipped
    _assert_same(old, new)


@pytest.mark.parametrize("block", [3000, 20_000])
def test_echo_from_the_framer_in_small_blocks(tmp_path, block):
    """After its first block the index takes the echo verdict from the
    framer's checksum reading: equal to the beams' own."""
    data, _ = _stream(200, 9, empty_every=2)
    path = _write(tmp_path / "b.rec", data, np.random.default_rng(block), bad_crc=(30,))
    out: list = []
    parts = list(sick._iter_decoded(path, block, index_only=True, map_out=out))
    assert len(parts) > 3 and out[0].layouts
    full = sick.read_sick(path)
    np.testing.assert_array_equal(out[0].echo, (full.ranges_mm != 0).any(axis=1))


def test_split_nonzero_range():
    rng = np.random.default_rng(3)
    bodies = [b"sSN LMDscandata " + bytes(rng.integers(0, 3, 40, dtype=np.uint8) * (i % 2))
              for i in range(30)] + [b"sAN x" + bytes(7)]
    buf = b"".join(cola.frame(b) for b in bodies)
    f = cola.split(buf, nonzero_range=(56, 20, 47))
    want = [any(b[12:39]) if len(b) == 56 else False for b in bodies]
    assert f.nonzero.tolist() == want and any(want)
    assert f.start.tolist() == cola.split(buf).start.tolist()
    with pytest.raises(ValueError):
        cola.split(buf, nonzero_range=(56, 4, 20))
