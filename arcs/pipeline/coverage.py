"""Does every declared sensor deliver data over the drive? (issue 23)

A clearance report is read by people who were not in the vehicle: a stream
that holds nothing usable, or covers materially less of the drive than the
others, must stop ``arcs process`` with one line naming the file and how
much is missing, unless the user said to go on without it
(``--allow-missing SENSOR``, ``--allow-partial``).  Then the outputs say
which sensor or stretch is missing (:func:`mark_results`).

The drive is the hull of the host-time spans of every usable stream.  A
stream misses the part of the drive before its first sample, after its
last one, and its internal gaps longer than :data:`GAP_S` (or 10 sample
periods).  It covers *materially less* when it misses more than
``max(MATERIAL_S, MATERIAL_FRACTION * drive)``, not counting up to
:data:`SKEW_S` at either end (the start-up skew between the streams of a
logger) : an IMU gap of a few samples is not material; half a drive is.
Any missing stretch longer than GAP_S that holds a detected structure is
marked in the results even when it is not material.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcs.errors import SessionError

__all__ = ["StreamCoverage", "stream_times", "time_order_problem", "assess", "mark_results",
           "GAP_S", "MATERIAL_S", "MATERIAL_FRACTION"]

GAP_S = 0.25                 # an internal gap counts as missing from this long on
SKEW_S = 1.0                 # a stream may start or end this much after/before the others
MATERIAL_S = 0.25            # missing less than this never matters ...
MATERIAL_FRACTION = 0.05     # ... nor less than this share of the drive


@dataclass
class StreamCoverage:
    """What one declared stream covers of the drive (host seconds)."""

    sensor: str
    file: str
    kind: str
    samples: int                      # usable samples (scans, IMU messages, pulse frames)
    unit: str = "samples"
    t_first: float | None = None
    t_last: float | None = None
    gaps: list = field(default_factory=list)      # [(t0, t1)] internal gaps > GAP_S
    missing: list = field(default_factory=list)   # [(t0, t1)] of the drive without data
    missing_s: float = 0.0
    counted_s: float = 0.0            # missing_s without up to SKEW_S at either end
    drive_s: float = 0.0
    detail: str = ""                  # what the reader met, for the error line

    @property
    def usable(self) -> bool:
        return self.samples >= 2 and self.t_first is not None

    @property
    def material(self) -> bool:
        return self.usable and self.counted_s > max(MATERIAL_S, MATERIAL_FRACTION * self.drive_s)


def _clean(t) -> np.ndarray:
    """Sorted finite times without isolated outliers (a record stamped 0 or
    a year off among good ones): a sample more than 1 s from the median of
    its 5 neighbours in stream order is not a sample of the drive."""
    t = np.asarray(t, np.float64)
    t = t[np.isfinite(t)]
    if t.size >= 5:
        from numpy.lib.stride_tricks import sliding_window_view

        med = np.median(sliding_window_view(np.pad(t, 2, mode="edge"), 5), axis=1)
        t = t[np.abs(t - med) <= 1.0]
    return np.sort(t)


def stream_times(sensor: str, file, kind: str, t_s, unit: str = "samples", detail: str = "") -> StreamCoverage:
    """A :class:`StreamCoverage` of samples at host times ``t_s`` (seconds),
    before the drive is known (see :func:`assess`)."""
    t = _clean(t_s)
    cov = StreamCoverage(sensor, str(file), kind, int(t.size), unit=unit, detail=detail)
    if t.size >= 2:
        cov.t_first, cov.t_last = float(t[0]), float(t[-1])
        dt = np.diff(t)
        lim = max(GAP_S, 10.0 * float(np.median(dt)))
        k = np.flatnonzero(dt > lim)
        cov.gaps = [(float(t[i]), float(t[i + 1])) for i in k[:1000]]
    return cov


def time_order_problem(path, t_ns, unit: str = "frames") -> str | None:
    """A sentence when more than 1 % (and more than 2) of a stream's host
    times go back before the latest one, or more than 10 % repeat the one
    before; else None (one odd stamp is a glitch, not a problem)."""
    t = np.asarray(t_ns, np.int64)
    if t.size < 2:
        return None
    hi = np.maximum.accumulate(t)[:-1]
    back = t[1:] < hi
    rep = (t[1:] == t[:-1]) & ~back
    lim = max(2, t.size // 100)
    if back.sum() > lim:
        i = int(np.argmax(back)) + 1
        return (f"{path}: host times go backwards in {int(back.sum())} of {t.size} {unit} "
                f"(first at {unit[:-1]} {i + 1}, by up to {float((hi[back] - t[1:][back]).max()) * 1e-9:.3f} s)")
    if rep.sum() > max(lim, t.size // 10):
        i = int(np.argmax(rep)) + 1
        return (f"{path}: {int(rep.sum())} of {t.size} {unit} repeat the host time of the one before "
                f"(first at {unit[:-1]} {i + 1}): written twice?")
    return None


def assess(covs: list[StreamCoverage], allow_missing=(), allow_partial: bool = False) -> dict:
    """Fill in each stream's missing stretches against the drive and raise
    a SessionError for the first stream that is unusable or covers
    materially less, unless allowed.  Returns a summary for quality.json."""
    allow = set(allow_missing or ())
    known = {c.sensor for c in covs}
    unknown = sorted(allow - known)
    if unknown:
        raise SessionError(f"--allow-missing {unknown[0]}: no such sensor in session.toml "
                           f"(sensors: {', '.join(sorted(known))})")
    good = [c for c in covs if c.usable]
    lo = min((c.t_first for c in good), default=0.0)
    hi = max((c.t_last for c in good), default=0.0)
    drive = max(0.0, hi - lo)
    for c in covs:
        c.drive_s = drive
        if not c.usable:
            c.missing = [(lo, hi)]
            c.missing_s = drive
            continue
        miss = []
        if c.t_first - lo > 0:
            miss.append((lo, c.t_first))
        miss += [g for g in c.gaps if g[1] - g[0] > GAP_S]
        if hi - c.t_last > 0:
            miss.append((c.t_last, hi))
        c.missing = miss
        c.missing_s = float(sum(b - a for a, b in miss))
        c.counted_s = float(sum(b - a for a, b in c.gaps if b - a > GAP_S)
                            + max(0.0, c.t_first - lo - SKEW_S) + max(0.0, hi - c.t_last - SKEW_S))
    for c in covs:
        if not c.usable and c.sensor not in allow:
            what = f"0 usable {c.unit}" if c.samples == 0 else f"only {c.samples} usable {c.unit}"
            raise SessionError(f"{c.file}: {what}{' (' + c.detail + ')' if c.detail else ''}; "
                               f"sensor {c.sensor!r} delivers no data over the drive "
                               f"(--allow-missing {c.sensor} processes without it)")
    for c in covs:
        if c.material and not (allow_partial or c.sensor in allow):
            big = sorted(sorted([m for m in c.missing if m[1] - m[0] >= 0.05],
                                key=lambda ab: ab[0] - ab[1])[:3])
            where = ", ".join(f"{a - lo:.1f}-{b - lo:.1f} s" for a, b in big)
            raise SessionError(f"{c.file}: covers {drive - c.missing_s:.1f} s of the {drive:.1f} s drive; "
                               f"{c.missing_s:.1f} s ({100 * c.missing_s / max(drive, 1e-9):.0f} %) missing "
                               f"({where} after the start); the stream is cut short or has gaps "
                               f"(--allow-partial processes what is there)")
    return {"drive_s": drive, "t_start": lo, "t_end": hi,
            "streams": {c.sensor: {"file": c.file, "usable": c.usable, "samples": c.samples,
                                   "missing_s": round(c.missing_s, 3),
                                   "material": bool(c.material or not c.usable),
                                   "missing": [[round(a - lo, 3), round(b - lo, 3)] for a, b in c.missing]}
                        for c in covs}}


def mark_results(results: dict, covs: list[StreamCoverage], chainage, t_range=None) -> None:
    """Say in ``results`` (results.json) which sensor or stretch is missing:
    top-level ``partial``, ``missing_sensors``, ``missing`` (stretches), and
    ``without`` on every structure and lane whose stretch a missing sensor
    does not cover.  ``chainage(t)`` maps host seconds to chainage over
    the trajectory's times ``t_range``; a stretch beyond them has no
    known chainage there (``null``: the drive went on without a trajectory)."""
    missing_sensors = sorted(c.sensor for c in covs if not c.usable)
    stretches = []
    t0 = min((x.t_first for x in covs if x.usable), default=0.0)
    spans = [(s.get("start_chainage_m"), s.get("end_chainage_m")) for s in results.get("structures", [])]
    for c in covs:
        for a, b in c.missing:
            if c.usable and b - a <= GAP_S:
                continue
            ca, cb = sorted((float(chainage(a)), float(chainage(b))))
            near = any(lo is None or hi is None or (ca <= hi + 1.0 and cb >= lo - 1.0) for lo, hi in spans)
            lo_t, hi_t = t_range if t_range is not None else (a, b)
            c_from = round(ca, 2) if a >= lo_t - 0.05 else None
            c_to = round(cb, 2) if b <= hi_t + 0.05 else None
            if not (c.material or not c.usable or near):
                continue          # a start-up skew, a short gap where nothing was found
            stretches.append({"sensor": c.sensor, "file": Path(c.file).name, "whole_drive": not c.usable,
                              "from_s": round(a - t0, 3),
                              "duration_s": round(b - a, 3),
                              "from_chainage_m": c_from, "to_chainage_m": c_to})
    results["partial"] = bool(stretches)
    results["missing_sensors"] = missing_sensors
    if stretches:
        results["missing"] = stretches
    for s in results.get("structures", []):
        lo, hi = s.get("start_chainage_m"), s.get("end_chainage_m")
        without = sorted({m["sensor"] for m in stretches
                          if m["whole_drive"] or lo is None or hi is None
                          or ((m["from_chainage_m"] is None or m["from_chainage_m"] <= hi + 1.0)
                              and (m["to_chainage_m"] is None or m["to_chainage_m"] >= lo - 1.0))})
        if without:
            s["without"] = without
            for ln in s.get("lanes", []):
                ln["without"] = without
            if s.get("below_posted") is False:
                # "not below its sign" cannot be said from part of the data
                s["below_posted"] = None
