"""The ``.mat`` recording reader (scipy.io, MAT v5): scans of a scanner from MATLAB.

The paper's acquisition GUI exported each scanner's recording to a ``.mat``
file and its processing (DPA) was written in MATLAB (paper, section 2.4).
``arcs export-mat`` (:mod:`arcs.report.matlab`) writes the same kind of file
from a session; :func:`read_mat_recording` reads such a file back (or one
made by another tool) so ``arcs process`` can use it.

Scanner variables (one MATLAB struct per scanner, named by the sensor id,
e.g. ``lms111``; a file with a single scanner may instead hold the fields as
top-level variables).  S scans, B beams:

=================  ==========  ===============================================
field              shape       meaning
=================  ==========  ===============================================
``t_s``            S x 1       time of beam 0 of each scan, seconds, host clock
                               (Unix epoch; same clock as the IMU and
                               odometer streams), double
``angle_deg``      1 x B or    telegram angle phi of each beam, degrees
                   S x B       (contract 1.2: phi = start + i*step; phi=90 up
                               for the standard mounting), double
``range_m``        S x B       range in metres; 0 or NaN = no echo, double
``remission``      S x B       RSSI as sent (optional; zeros when absent)
``scan_freq_hz``   1 x 1 or    scan frequency (optional; default: from the
                   S x 1       median interval of ``t_s``)
``sensor``         char        scanner id (optional; default: struct name,
                               or the file stem for top-level variables)
``role``           char        "profile" or "detail" (optional)
=================  ==========  ===============================================

See also ``docs/MATLAB.md``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arcs.errors import ArcsError

__all__ = ["MatScans", "read_mat_recording", "to_scanset", "read_mat_scanset", "mat_scan_index"]

_SCAN_FIELDS = ("t_s", "angle_deg", "range_m")


@dataclass
class MatScans:
    """One scanner's scans read from a ``.mat`` recording.

    Fields mirror :class:`arcs.io.sick.ScanSet` where they exist, so the
    pipeline can treat both alike: ``host_time_ns`` (S,) int64 beam-0 time
    on the host clock; ``start_angle_deg``/``step_deg`` (S,) float64;
    ``ranges_mm`` (S, B) float64 (0 = no echo); ``rssi`` (S, B) float32 or
    None; ``scan_freq_hz`` (S,) float64.  ``scan`` (S,) int64 is 0..S-1.
    ``angle_deg`` (S, B) keeps the angles as given.
    """

    sensor: str
    role: str | None
    scan: np.ndarray
    host_time_ns: np.ndarray
    scan_freq_hz: np.ndarray
    start_angle_deg: np.ndarray
    step_deg: np.ndarray
    angle_deg: np.ndarray
    ranges_mm: np.ndarray
    rssi: np.ndarray | None

    def __len__(self) -> int:
        return int(self.host_time_ns.size)


def _field(rec, name):
    """A field of a scipy-loaded struct (mat_struct or dict), or None."""
    if isinstance(rec, dict):
        return rec.get(name)
    return getattr(rec, name, None) if hasattr(rec, "_fieldnames") and name in rec._fieldnames else None


def _text(v, default=None):
    if v is None:
        return default
    if isinstance(v, str):
        return v
    a = np.asarray(v)
    if a.dtype.kind in "US":
        return "".join(a.ravel().tolist()) if a.size else default
    return default


def _scans_from(path: Path, name: str, rec) -> MatScans:
    where = f"{path}: {name}"
    missing = [f for f in _SCAN_FIELDS if _field(rec, f) is None]
    if missing:
        raise ArcsError(f"{where}: missing variable(s) {', '.join(missing)} "
                        "(expected t_s, angle_deg, range_m; see docs/MATLAB.md)")
    try:
        t = np.asarray(_field(rec, "t_s"), dtype=np.float64).ravel()
        rng = np.atleast_2d(np.asarray(_field(rec, "range_m"), dtype=np.float64))
        ang = np.atleast_2d(np.asarray(_field(rec, "angle_deg"), dtype=np.float64))
    except (TypeError, ValueError) as err:
        raise ArcsError(f"{where}: t_s, angle_deg and range_m must be numeric ({err})") from None
    s = t.size
    if rng.shape[0] != s and rng.shape[1] == s and s > 1:
        rng = rng.T  # stored B x S: MATLAB users often keep one scan per column
    if rng.shape[0] != s:
        raise ArcsError(f"{where}: range_m is {rng.shape[0]} x {rng.shape[1]} but t_s has {s} scans")
    b = rng.shape[1]
    if ang.shape == (b, 1) or ang.shape == (1, b):
        ang = np.broadcast_to(ang.reshape(1, b), (s, b))
    elif ang.shape == (b, s) and s != b:
        ang = ang.T
    if ang.shape != (s, b):
        raise ArcsError(f"{where}: angle_deg is {ang.shape[0]} x {ang.shape[1]}, expected 1 x {b} or {s} x {b}")
    if s and not np.all(np.isfinite(t)):
        raise ArcsError(f"{where}: t_s has non-finite values")
    if s > 1 and np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ArcsError(f"{where}: t_s must increase (scan {i + 1} at {t[i + 1]!r} after {t[i]!r})")
    if b < 2:
        raise ArcsError(f"{where}: need at least 2 beams per scan, found {b}")
    step = np.diff(ang, axis=1)
    st = np.median(step, axis=1)
    # the contract's beam geometry needs a uniform step (phi = start + i*step)
    if np.any(np.abs(step - st[:, None]) > 1e-4 * np.maximum(1.0, np.abs(st[:, None]))) or np.any(st == 0):
        raise ArcsError(f"{where}: angle_deg must be evenly spaced within each scan")
    rem = _field(rec, "remission")
    rssi = None
    if rem is not None:
        rssi = np.atleast_2d(np.asarray(rem, dtype=np.float32))
        if rssi.shape == (b, s) and s != b:
            rssi = rssi.T
        if rssi.shape != (s, b):
            raise ArcsError(f"{where}: remission is {rssi.shape[0]} x {rssi.shape[1]}, expected {s} x {b}")
    f = _field(rec, "scan_freq_hz")
    if f is not None:
        freq = np.asarray(f, dtype=np.float64).ravel()
        freq = np.broadcast_to(freq, (s,)).copy() if freq.size in (1, s) else None
        if freq is None:
            raise ArcsError(f"{where}: scan_freq_hz must be a scalar or have one value per scan")
    else:
        freq = np.full(s, 1.0 / np.median(np.diff(t)) if s > 1 else np.nan)
    mm = np.nan_to_num(rng * 1000.0, nan=0.0)
    mm[mm < 0] = 0.0
    sensor = _text(_field(rec, "sensor"), name)
    return MatScans(sensor=sensor, role=_text(_field(rec, "role")), scan=np.arange(s, dtype=np.int64),
                    host_time_ns=np.round(t * 1e9).astype(np.int64), scan_freq_hz=freq,
                    start_angle_deg=ang[:, 0].copy(), step_deg=st, angle_deg=np.ascontiguousarray(ang),
                    ranges_mm=mm, rssi=rssi)


def read_mat_recording(path) -> dict[str, MatScans]:
    """Read a ``.mat`` scanner recording (variable names: module docstring).

    Parameters
    ----------
    path : path-like
        A MAT v4/v5 file (v7.3/HDF5 is not supported by scipy: save with
        ``save(..., '-v7')``).

    Returns
    -------
    dict
        sensor id -> :class:`MatScans`, in file order.

    Raises
    ------
    ArcsError
        Not a readable MAT file, no scanner in it, or inconsistent shapes.
    """
    import scipy.io

    path = Path(path)
    try:
        m = scipy.io.loadmat(os.fspath(path), squeeze_me=True, struct_as_record=False)
    except FileNotFoundError:
        raise ArcsError(f"{path}: no such file") from None
    except NotImplementedError:
        raise ArcsError(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7") from None
    except (ValueError, TypeError, OSError, scipy.io.matlab.MatReadError) as err:
        raise ArcsError(f"{path}: not a readable MAT file: {err}") from None
    out: dict[str, MatScans] = {}
    if all(k in m for k in _SCAN_FIELDS):
        sc = _scans_from(path, path.stem, m)
        out[sc.sensor] = sc
    for name, v in m.items():
        if name.startswith("__") or not hasattr(v, "_fieldnames"):
            continue
        if all(f in v._fieldnames for f in _SCAN_FIELDS):
            sc = _scans_from(path, name, v)
            out[sc.sensor] = sc
    if not out:
        raise ArcsError(f"{path}: no scanner recording found (need t_s, angle_deg, range_m, "
                        "top level or in a struct; see docs/MATLAB.md)")
    return out


def to_scanset(ms: MatScans):
    """Wrap a :class:`MatScans` as an :class:`arcs.io.sick.ScanSet`.

    A ``.mat`` recording has one time per scan, already on the host clock.
    The device clock fields are set to that same time (microseconds from
    the first scan, "time of transmission" = scan start) and
    ``host_time_ns`` to the scan start, so the pipeline's clock fit
    (:func:`arcs.pipeline.clock.fit_sick_clock`) maps device time to host
    time with zero offset and drift and beam 0 keeps the time it was given.
    """
    from arcs.io.sick import ScanSet, SickStats

    s, b = ms.ranges_mm.shape
    t_ns = ms.host_time_ns.astype(np.int64)
    dev_us = (t_ns - t_ns[0]) // 1000 if s else np.zeros(0, np.int64)
    z2 = np.zeros((s, 2), np.uint8)
    return ScanSet(sensor=ms.sensor, scan=ms.scan.copy(), host_time_ns=t_ns, device_time_us=dev_us,
                   transmit_time_us=dev_us.copy(), telegram_counter=ms.scan.copy(),
                   scan_counter=ms.scan.copy(), scan_freq_hz=ms.scan_freq_hz.astype(float),
                   meas_freq_hz=ms.scan_freq_hz * b, start_angle_deg=ms.start_angle_deg.astype(float),
                   step_deg=ms.step_deg.astype(float), n_beams=np.full(s, b, np.int32),
                   ranges_mm=ms.ranges_mm, rssi=ms.rssi, rssi_bits=0 if ms.rssi is None else 16,
                   channels={"DIST1": ms.ranges_mm} | ({} if ms.rssi is None else {"RSSI1": ms.rssi}),
                   device_number=np.zeros(s, np.int64), serial_number=np.zeros(s, np.int64),
                   device_status=z2, inputs=z2.copy(), outputs=z2.copy(), encoders=None, position=None,
                   device_name=None, comment=None, timestamp=None, events=None,
                   stats=SickStats(scans=s, telegrams=s))


def read_mat_scanset(path, sensor: str | None = None):
    """One scanner of a ``.mat`` recording as an :class:`arcs.io.sick.ScanSet`.

    Parameters
    ----------
    path : path-like
    sensor : str, optional
        The scanner's id (struct name or ``sensor`` field); may be omitted
        when the file holds a single scanner.

    Raises
    ------
    ArcsError
        The scanner is not in the file, or the file names several and
        ``sensor`` is not given.
    """
    recs = read_mat_recording(path)
    if sensor is None:
        if len(recs) != 1:
            raise ArcsError(f"{path}: holds {len(recs)} scanners ({', '.join(recs)}); name one")
        return to_scanset(next(iter(recs.values())))
    if sensor not in recs:
        if len(recs) == 1:
            # a single-scanner file named after something else: it is this sensor
            ss = to_scanset(next(iter(recs.values())))
            ss.sensor = sensor
            return ss
        raise ArcsError(f"{path}: no scanner {sensor!r} (found {', '.join(recs)})")
    return to_scanset(recs[sensor])


def mat_scan_index(ss):
    """The :class:`arcs.io.sick.ScanIndex` (times and counters) of a ScanSet."""
    from arcs.io.sick import ScanIndex

    return ScanIndex(ss.sensor, scan=ss.scan, host_time_ns=ss.host_time_ns,
                     device_time_us=ss.device_time_us, transmit_time_us=ss.transmit_time_us,
                     telegram_counter=ss.telegram_counter, scan_counter=ss.scan_counter,
                     scan_freq_hz=ss.scan_freq_hz, n_beams=ss.n_beams, stats=ss.stats)
