"""``arcs inspect SESSION [--json]``: what was recorded, and how healthy it is.

:func:`inspect_session` computes, per stream of the manifest: messages
(telegrams, MTData2 messages or CAN frames) and samples (scans), the mean
rate, the gaps longer than two periods (with their times), checksum and
CRC failures, device-clock wraps, the time span and the names of skipped
telegrams.  :func:`format_report` renders that dict for people; the
command prints it, or the dict as JSON with ``--json``.

Gaps are found on the device clock where the stream has one (SICK "time
since start-up", Xsens SampleTimeFine): it ticks exactly once per sample,
while host receive times bunch up when the network or the serial driver
delivers several samples in one read.  The CAN log has only host times.
"""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime
from pathlib import Path

import click
import numpy as np

from arcs.errors import ArcsError
from arcs.session import SensorConfig, Session, load_session

__all__ = ["inspect_session", "inspect_stream", "format_report", "inspect_cmd"]

# Gaps listed in full up to this many per stream (all are counted).
MAX_LISTED_GAPS = 50


def _iso(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).isoformat(timespec="milliseconds")


def _timing(host_ns: np.ndarray, clock: np.ndarray | None = None, tick_s: float = 1e-9) -> dict:
    """Span, mean rate and gaps of a sample stream.

    ``host_ns``: host times (int64 ns) of the samples; ``clock``: the same
    samples on the device clock in integer ticks of ``tick_s`` seconds
    (None: use host time).  A gap is a step longer than twice the median
    step, compared in integer ticks so that exactly two periods (one lost
    sample) is never a gap by rounding.
    """
    n = int(host_ns.size)
    out: dict = {"samples": n}
    if n == 0:
        out.update(start_utc=None, end_utc=None, span_s=0.0, mean_rate_hz=None,
                   period_s=None, gaps=0, gap_list=[])
        return out
    span = float(host_ns[-1] - host_ns[0]) / 1e9
    out.update(start_utc=_iso(int(host_ns[0])), end_utc=_iso(int(host_ns[-1])), span_s=span,
               mean_rate_hz=(n - 1) / span if n > 1 and span > 0 else None)
    ticks = np.asarray(host_ns if clock is None else clock, np.int64)
    if clock is None:
        tick_s = 1e-9
    d = np.diff(ticks)
    if d.size == 0:
        out.update(period_s=None, gaps=0, gap_list=[])
        return out
    period = step = float(np.median(d))
    if period <= 0:
        # Host times bunched (several samples per read): the period is the
        # mean step, and a gap is a pause longer than two typical pauses
        # between reads.
        period = float(ticks[-1] - ticks[0]) / d.size
        nz = d[d > 0]
        step = float(np.median(nz)) if nz.size else 0.0
    out["period_s"] = period * tick_s
    big = np.flatnonzero(d > 2 * step) if step > 0 else np.zeros(0, np.int64)
    out["gaps"] = int(big.size)
    out["gap_list"] = [
        {"after_sample": int(i), "at_utc": _iso(int(host_ns[i])),
         "at_s": float(host_ns[i] - host_ns[0]) / 1e9, "duration_s": float(d[i]) * tick_s,
         "missing": int(round(d[i] / period)) - 1}
        for i in big[:MAX_LISTED_GAPS]
    ]
    return out


def _sick(path: Path) -> dict:
    from arcs.io.sick import read_sick_index

    ix = read_sick_index(path)
    st = ix.stats
    res = {"unit": "scans", "messages": int(st.telegrams), "scans": int(st.scans)}
    res.update(_timing(ix.host_time_ns, ix.device_time_us, 1e-6))
    sc = np.diff(ix.scan_counter)
    res.update(
        checksum_failures=int(st.checksum_failures), crc_failures=int(st.crc_failures),
        dropped_at_crc_gaps=int(st.gap_dropped), garbage_bytes=int(st.garbage_bytes),
        clock_wraps=int(st.clock_wraps), truncated_tail_bytes=int(st.truncated_tail_bytes),
        skipped={str(k): int(v) for k, v in sorted(st.skipped.items())},
        scan_counter_jumps=int(np.count_nonzero(sc != 1)),
        scan_freq_hz=sorted({float(f) for f in np.unique(ix.scan_freq_hz)}),
        beams=sorted({int(b) for b in np.unique(ix.n_beams)}),
    )
    rst = getattr(ix, "rec_stats", None)
    res["_problems"] = [p for p in (rst.time_order_problem(path) if rst is not None else None,) if p]
    res["_t_ns"] = ix.host_time_ns
    return res


def _xsens(path: Path) -> dict:
    from arcs.io.xsens import MID_NAMES, STF_HZ, read_xsens

    imu = read_xsens(path)
    st = imu.stats
    res = {"unit": "samples", "messages": int(st.messages + sum(st.skipped_mids.values())),
           "scans": int(len(imu))}
    stf = imu.sample_time_fine
    have_clock = len(imu) > 1 and bool(np.all(stf >= 0))
    res.update(_timing(imu.host_time_ns, stf if have_clock else None, 1.0 / STF_HZ))
    pc = imu.packet_counter[imu.packet_counter >= 0]
    lost = int(np.sum((np.diff(pc) - 1) % 65536)) if pc.size > 1 else 0
    res.update(
        checksum_failures=int(st.checksum_failures), crc_failures=int(st.crc_failures),
        dropped_at_crc_gaps=int(st.cut_by_gap), garbage_bytes=int(st.garbage_bytes),
        clock_wraps=int(st.sample_time_wraps), truncated_tail_bytes=int(st.truncated_tail_bytes),
        skipped={f"{m:#04x} {MID_NAMES.get(m, '?')}": int(c)
                 for m, c in sorted(st.skipped_mids.items())},
        malformed=int(st.malformed),
        skipped_ids={f"{x:#06x}": int(c) for x, c in sorted(st.skipped_ids.items())},
        packets_lost_by_counter=lost,
        fields=[k for k in ("euler_deg", "quat", "acc", "gyr")
                if getattr(imu, k) is not None and not np.all(np.isnan(getattr(imu, k)))],
    )
    res["_problems"] = [st.time_order] if st.time_order else []
    res["_t_ns"] = imu.host_time_ns
    return res


def _can(session: Session, sensor: SensorConfig) -> dict:
    from arcs.io.can import read_odometer

    odo = read_odometer(session, sensor)
    st = odo.stats
    res = {"unit": "pulse frames", "messages": int(st.frames), "scans": int(len(odo))}
    res.update(_timing(odo.t_ns))
    res.update(
        checksum_failures=0, crc_failures=0, clock_wraps=0,
        malformed_lines=int(st.malformed), malformed_line_numbers=list(st.malformed_lines[:20]),
        error_frames=int(st.error_frames), short_frames=int(st.short_frames),
        counter_back_steps=int(st.counter_back_steps), time_back_steps=int(st.time_back_steps),
        pressure_frames=int(odo.pressure_t_ns.size),
        skipped={f"{k:#x}": int(v) for k, v in sorted(st.unused_ids.items())},
    )
    from arcs.pipeline.coverage import time_order_problem

    res["_problems"] = [p for p in (time_order_problem(session.path(sensor), odo.t_ns, "pulse frames"),) if p]
    res["_t_ns"] = odo.t_ns
    return res


def inspect_stream(session: Session, sensor: SensorConfig) -> dict:
    """Health summary of one stream of a session (see module docstring)."""
    path = session.path(sensor)
    if not path.is_file():
        raise ArcsError(f"{path}: no such file")
    base = {"id": sensor.id, "kind": sensor.kind, "file": sensor.file,
            "bytes": os.path.getsize(path)}
    if path.suffix.lower() == ".rec":
        from arcs.io.rec import RecReader

        with RecReader(path) as rd:
            kind = rd.header.get("kind")
        if kind != sensor.kind:
            raise ArcsError(f"{path}: the file's header says kind {kind!r}, but session.toml "
                            f"declares sensor {sensor.id!r} as {sensor.kind!r}")
    if sensor.kind == "sick-lmdscandata":
        base["role"] = sensor.role
        base.update(_sick(path))
    elif sensor.kind == "xsens-mtdata2":
        base.update(_xsens(path))
    else:
        base.update(_can(session, sensor))
    return base


def inspect_session(folder: str | os.PathLike) -> dict:
    """Inspect every stream of a session folder.

    Returns a JSON-ready dict ``{"session": {...}, "streams": [...]}``; a
    stream that cannot be read has an ``"error"`` entry instead of counts.
    Raises :class:`~arcs.errors.SessionError` for a missing folder or an
    invalid manifest.
    """
    from arcs.pipeline.coverage import assess, stream_times

    s = load_session(folder)
    streams, covs = [], []
    for sensor in s.sensors:
        try:
            st = inspect_stream(s, sensor)
        except ArcsError as err:
            streams.append({"id": sensor.id, "kind": sensor.kind, "file": sensor.file,
                            "error": str(err)})
            continue
        st["problems"] = st.pop("_problems", [])
        st["time_order"] = bool(st["problems"])
        t_ns = st.pop("_t_ns")
        covs.append((st, stream_times(sensor.id, s.path(sensor), sensor.kind,
                                      np.asarray(t_ns, np.int64) * 1e-9, st["unit"])))
        streams.append(st)
    # every declared stream delivers data over the drive (as arcs process
    # requires it): 0 usable samples and material gaps are problems
    summary = assess([c for _, c in covs], [c.sensor for _, c in covs], allow_partial=True)
    for st, c in covs:
        if not c.usable:
            st["problems"].insert(0, f"{c.samples} usable {c.unit}")
            st["unusable"] = True
        elif c.material:
            big = sorted(sorted([m for m in c.missing if m[1] - m[0] >= 0.05],
                                key=lambda ab: ab[0] - ab[1])[:3])
            st["problems"].append(
                f"covers {c.drive_s - c.missing_s:.1f} s of the {c.drive_s:.1f} s drive: "
                f"{c.missing_s:.1f} s missing ("
                + ", ".join(f"{a - summary['t_start']:.1f}-{b - summary['t_start']:.1f} s" for a, b in big)
                + " after the start)")
            st["partial"] = True
    return {"session": {"id": s.id, "folder": str(s.folder), "route": s.route,
                        "started_utc": s.started_utc, "sensors": len(s.sensors)},
            "drive_s": summary["drive_s"], "streams": streams}


def _num(v, fmt="{:.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def format_report(rep: dict) -> str:
    """Plain-text rendering of :func:`inspect_session`'s dict."""
    s = rep["session"]
    lines = [f"session {s['id']}  ({s['folder']})"]
    if s.get("route"):
        lines[0] += f"  route: {s['route']}"
    head = f"{'stream':<12} {'kind':<17} {'messages':>9} {'samples':>8} {'rate Hz':>9} " \
           f"{'span s':>9} {'gaps':>5} {'cksum':>6} {'crc':>4} {'wraps':>5}"
    lines += ["", head, "-" * len(head)]
    for st in rep["streams"]:
        if "error" in st:
            lines.append(f"{st['id']:<12} {st['kind']:<17} ERROR: {st['error']}")
            continue
        lines.append(
            f"{st['id']:<12} {st['kind']:<17} {st['messages']:>9} {st['scans']:>8} "
            f"{_num(st['mean_rate_hz'], '{:.2f}'):>9} {st['span_s']:>9.2f} {st['gaps']:>5} "
            f"{st['checksum_failures']:>6} {st['crc_failures']:>4} {st['clock_wraps']:>5}")
    for st in rep["streams"]:
        if "error" in st:
            continue
        lines += ["", f"{st['id']} ({st['kind']}, {st['file']}, {st['bytes']} bytes)"]
        lines.append(f"  time span   {st['start_utc']} .. {st['end_utc']}"
                     f"  ({st['span_s']:.3f} s)")
        if st.get("period_s"):
            lines.append(f"  period      {st['period_s'] * 1e3:.3f} ms"
                         f"  (mean rate {_num(st['mean_rate_hz'], '{:.3f}')} Hz)")
        for g in st["gap_list"]:
            lines.append(f"  gap         at {g['at_utc']} (+{g['at_s']:.3f} s): "
                         f"{g['duration_s'] * 1e3:.1f} ms, ~{g['missing']} missing")
        if st["gaps"] > len(st["gap_list"]):
            lines.append(f"  ...         {st['gaps'] - len(st['gap_list'])} more gaps")
        extra = {k: v for k, v in st.items() if k in (
            "dropped_at_crc_gaps", "garbage_bytes", "truncated_tail_bytes", "scan_counter_jumps",
            "malformed", "packets_lost_by_counter", "malformed_lines", "error_frames",
            "short_frames", "counter_back_steps", "time_back_steps", "pressure_frames") and v}
        if extra:
            lines.append("  problems    " + ", ".join(f"{k} {v}" for k, v in extra.items()))
        for p in st.get("problems", []):
            lines.append(f"  PROBLEM     {p}")
        if st.get("malformed_line_numbers"):
            lines.append("  bad lines   " + ", ".join(map(str, st["malformed_line_numbers"])))
        for key, label in (("scan_freq_hz", "scan freq"), ("beams", "beams"),
                           ("fields", "fields")):
            if st.get(key):
                lines.append(f"  {label:<11} " + ", ".join(str(v) for v in st[key]))
        if st.get("skipped"):
            lines.append("  skipped     " + ", ".join(f"{k} x{v}" for k, v in st["skipped"].items()))
        if st.get("skipped_ids"):
            lines.append("  skipped ids " + ", ".join(f"{k} x{v}" for k, v in
                                                      st["skipped_ids"].items()))
    return "\n".join(lines)


@click.command("inspect")
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def inspect_cmd(session: Path, as_json: bool) -> None:
    """Summarise the streams of SESSION: counts, rates, gaps, failures."""
    rep = inspect_session(session)
    if as_json:
        click.echo(json.dumps(rep, indent=2))
    else:
        click.echo(format_report(rep))
    bad = [s for s in rep["streams"] if "error" in s]
    if bad:
        raise ArcsError(f"{len(bad)} stream(s) could not be read; first: {bad[0]['error']}")
    # a stream arcs process cannot use: exit 2 (coverage gaps are listed as
    # problems; arcs process refuses them unless --allow-partial)
    bad = [s for s in rep["streams"] if s.get("unusable") or s.get("time_order")]
    if bad:
        where, what = str(session / bad[0]["file"]), bad[0]["problems"][0]
        raise ArcsError(f"{len(bad)} stream(s) unusable; first: "
                        + (what if what.startswith(where) else f"{where}: {what}"))
