"""A small synthetic session for the driver tests (no simulator needed).

Two scanners (a 50 Hz LMS111-like profile scanner, 541 beams with 16-bit
RSSI, and a 370 Hz LMS400-like detail scanner, 701 beams at 0.1 deg with
8-bit RSSI), a 400 Hz MTi and a 100 Hz wheel-pulse CAN odometer, with
host receive times that have a few ms of latency jitter.  Ranges and
counters are random so that a lost, duplicated or reordered scan shows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arcs.io.rec import RecWriter
from arcs.io.sick_encode import encode_scans
from arcs.io.xsens_encode import encode_mtdata2_many

T0_NS = 1_700_000_000_000_000_000

DBC = """VERSION ""

NS_ :

BS_:

BU_: ABS

BO_ 416 WHEEL_PULSES: 8 ABS
 SG_ FL : 0|16@1+ (1,0) [0|65535] "" Vector__XXX
 SG_ FR : 16|16@1+ (1,0) [0|65535] "" Vector__XXX
 SG_ RL : 32|16@1+ (1,0) [0|65535] "" Vector__XXX
 SG_ RR : 48|16@1+ (1,0) [0|65535] "" Vector__XXX

"""

SESSION_TOML = """[session]
id = "synthetic"
started_utc = "2023-11-14T22:13:20Z"
route = "test loop"
operator = "pytest"

[[sensor]]
id = "lms111"
kind = "sick-lmdscandata"
file = "lms111.rec"
role = "profile"
lever_arm_m = [-0.9, -0.45, 2.30]
rpy_deg = [90.0, 0.0, -90.0]

[[sensor]]
id = "lms400"
kind = "sick-lmdscandata"
file = "lms400.rec"
role = "detail"
lever_arm_m = [-0.9, 0.19, 2.33]
rpy_deg = [90.0, 0.0, -90.0]

[[sensor]]
id = "imu"
kind = "xsens-mtdata2"
file = "imu.rec"
lever_arm_m = [-0.9, 0.0, 2.25]
rpy_deg = [0.0, 0.0, 0.0]

[[sensor]]
id = "odometer"
kind = "can-wheel-pulses"
file = "odometer.log"
dbc = "vehicle.dbc"
pulse_signals = ["WHEEL_PULSES.FL", "WHEEL_PULSES.FR", "WHEEL_PULSES.RL", "WHEEL_PULSES.RR"]
counter_modulus = 65536
pulses_per_rev = 96
radius_m = 0.365

[[posted]]
name = "Test bridge"
chainage_m = 50.0
clearance_m = 4.4
"""


def _host_times(rng, n, rate_hz, t0_ns):
    dev = t0_ns + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    lat = rng.integers(300_000, 2_500_000, n)
    return np.maximum.accumulate(dev + lat)


def _write_rec(path, sensor, kind, stream: bytes, offsets, t_ns, rng):
    """Write the stream as records of one or two messages (as recv() might)."""
    with RecWriter(path, sensor, kind, "tcp://192.168.0.1:2112") as w:
        i, n = 0, len(t_ns)
        while i < n:
            k = min(n, i + int(rng.integers(1, 3)))
            w.write(int(t_ns[k - 1]), stream[offsets[i]:offsets[k]])
            i = k


def _scanner(path, sid, rng, *, seconds, freq, beams, start, step, rssi_bits, serial):
    n = int(seconds * freq)
    c0 = int(rng.integers(0, 60000))
    dist = rng.integers(1, 20000, (n, beams), dtype=np.int64)
    dist[rng.random((n, beams)) < 0.02] = 0
    rssi = rng.integers(0, 1 << rssi_bits, (n, beams), dtype=np.int64)
    t_dev = (np.arange(n) * 1e6 / freq).astype(np.int64) + 5_000_000
    stream, off = encode_scans(
        telegram_counter=c0 + np.arange(n), scan_counter=c0 + 7 + np.arange(n),
        time_since_startup_us=t_dev, time_of_transmission_us=t_dev + 900,
        scan_freq_hz=freq, meas_freq_hz=freq * beams, start_angle_deg=start, step_deg=step,
        dist1=dist, rssi1=rssi, rssi_bits=rssi_bits, serial_number=serial,
        return_offsets=True)
    t = _host_times(rng, n, freq, T0_NS + int(rng.integers(0, 5_000_000)))
    _write_rec(path, sid, "sick-lmdscandata", stream, off, t, rng)


def write_session(folder, seconds: float = 12.0, seed: int = 7) -> Path:
    """Write the synthetic session into ``folder`` (created) and return it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=False)
    rng = np.random.default_rng(seed)
    _scanner(folder / "lms111.rec", "lms111", rng, seconds=seconds, freq=50.0, beams=541,
             start=-45.0, step=0.5, rssi_bits=16, serial=18090362)
    _scanner(folder / "lms400.rec", "lms400", rng, seconds=seconds, freq=370.0, beams=701,
             start=55.0, step=0.1, rssi_bits=8, serial=11223344)
    n = int(seconds * 400)
    rows = encode_mtdata2_many(
        packet_counter=(1234 + np.arange(n)) & 0xFFFF, sample_time_fine=500_000 + 25 * np.arange(n),
        euler_deg=rng.normal(0, 2, (n, 3)), acc=rng.normal(0, 1, (n, 3)) + [0, 0, 9.81],
        gyr=rng.normal(0, 0.01, (n, 3)))
    off = np.arange(n + 1) * rows.shape[1]
    _write_rec(folder / "imu.rec", "imu", "xsens-mtdata2", rows.tobytes(), off,
               _host_times(rng, n, 400.0, T0_NS + 1_000_000), rng)
    n = int(seconds * 100)
    t = _host_times(rng, n, 100.0, T0_NS + 2_000_000)
    pulses = (np.cumsum(rng.integers(0, 40, (n, 4)), axis=0) + 65000) % 65536
    with open(folder / "odometer.log", "w") as fh:
        for k in range(n):
            s, ns = divmod(int(t[k]), 1_000_000_000)
            data = pulses[k].astype("<u2").tobytes().hex().upper()
            fh.write(f"({s}.{ns // 1000:06d}) can0 1A0#{data}\n")
    (folder / "vehicle.dbc").write_text(DBC)
    (folder / "session.toml").write_text(SESSION_TOML)
    return folder
