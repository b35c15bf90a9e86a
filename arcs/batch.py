"""``arcs batch``: process many sessions on Dask distributed.

Each session is processed by :func:`arcs.survey.process_session`
on a Dask worker (a :class:`distributed.LocalCluster` on the loopback
interface by default, or an existing scheduler given by address), into
``OUT/<session folder name>/``.  Afterwards a network summary is written:

- ``OUT/network_structures.csv``: every structure x lane of every session;
- ``OUT/index.html``: one row per session, linking its report.

A session that fails (bad input) does not stop the others: its error is
recorded in the summary and the command exits 2 at the end.
"""

from __future__ import annotations

import csv
import html
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import click

from arcs.errors import ArcsError

__all__ = ["BatchResult", "run_batch", "write_network_summary", "batch_cmd"]

log = logging.getLogger(__name__)


@dataclass
class BatchResult:
    """Outcome of one session in a batch."""

    session_dir: str
    out_dir: str
    ok: bool
    error: str = ""


def _process_one(session_dir: str, out_dir: str, options: dict) -> BatchResult:
    """Worker task: process one session; user errors become a failed result."""
    from arcs.pipeline.memory import tune_for_streaming
    from arcs.pipeline.process import ProcessOptions
    from arcs.survey import process_session

    tune_for_streaming()
    try:
        process_session(session_dir, out_dir, ProcessOptions(**options))
    except ArcsError as err:
        return BatchResult(session_dir, out_dir, False, str(err))
    return BatchResult(session_dir, out_dir, True)


def _out_names(sessions: list[Path]) -> list[str]:
    """Output sub-folder per session: the folder name, made unique."""
    names, seen = [], {}
    for s in sessions:
        base = s.resolve().name or "session"
        n = seen.get(base, 0)
        seen[base] = n + 1
        names.append(base if n == 0 else f"{base}-{n + 1}")
    return names


def run_batch(sessions, out, *, scheduler: str | None = None, workers: int = 2,
              options: dict | None = None, progress: bool = True) -> list[BatchResult]:
    """Process ``sessions`` into ``out`` on Dask.

    Parameters
    ----------
    sessions
        Session folders.
    out
        Output folder; each session goes to ``out/<name>/``.
    scheduler
        Address of an existing Dask scheduler (``tcp://host:port``); None
        starts a LocalCluster of ``workers`` single-threaded worker
        processes on 127.0.0.1.
    options
        Fields of :class:`arcs.pipeline.process.ProcessOptions`.
    """
    from distributed import Client, LocalCluster, as_completed

    sessions = [Path(s) for s in sessions]
    for s in sessions:
        if not (s / "session.toml").is_file():
            raise ArcsError(f"{s}: not a session folder (no session.toml)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    options = dict(options or {})
    names = _out_names(sessions)

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="20s")
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               silence_logs=logging.WARNING)
        client = Client(cluster)
    try:
        futures = [client.submit(_process_one, str(s), str(out / n), options, key=f"arcs-{n}",
                                 pure=False)
                   for s, n in zip(sessions, names, strict=True)]
        results: dict[str, BatchResult] = {}
        bar = None
        if progress:
            from rich.progress import Progress
            bar = Progress(transient=True)
            bar.start()
            task = bar.add_task("sessions", total=len(futures))
        try:
            for fut in as_completed(futures):
                r = fut.result()
                results[r.session_dir] = r
                if bar is not None:
                    bar.advance(task)
                if not r.ok:
                    log.error("%s", r.error)
        finally:
            if bar is not None:
                bar.stop()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    ordered = [results[str(s)] for s in sessions]
    write_network_summary(out, ordered)
    return ordered


_CSV_FIELDS = ["session", "session_dir", "structure", "kind", "name", "start_chainage_m",
               "end_chainage_m", "lane", "clearance_m", "uncertainty_m", "chainage_m",
               "from_start_m", "offset_from_left_border_m", "sensor", "posted_clearance_m",
               "below_posted", "may_be_lower_by_m",
               # appended (readers by position keep working): whether the lane is
               # trusted and why not, the sensors missing there, the structure's
               # clearance from its trusted lanes, and whether the session is partial
               "trusted", "doubt", "without", "measured_clearance_m", "partial",
               "lane_count_doubt", "kind_doubt"]


def write_network_summary(out: Path, results: list[BatchResult]) -> None:
    """Write ``network_structures.csv`` and ``index.html`` for a batch."""
    out = Path(out)
    rows, sessions = [], []
    for r in results:
        info = {"dir": r.out_dir, "session_dir": r.session_dir, "ok": r.ok, "error": r.error,
                "session": "", "distance_m": None, "structures": 0, "min_clearance_m": None,
                "below_posted": 0, "untrusted": 0, "unmeasured": 0, "lane_count_doubt": 0,
                "partial": False,
                "missing_sensors": []}
        res_path = Path(r.out_dir) / "results.json"
        if r.ok and res_path.is_file():
            res = json.loads(res_path.read_text())
            info["session"] = res.get("session", "")
            info["distance_m"] = res.get("distance_m")
            info["structures"] = len(res.get("structures", []))
            info["partial"] = bool(res.get("partial", False))
            info["missing_sensors"] = list(res.get("missing_sensors") or [])
            mins = []
            for s in res.get("structures", []):
                if s.get("below_posted"):
                    info["below_posted"] += 1
                info["lane_count_doubt"] += bool(s.get("lane_count_doubt"))
                # a structure's clearance is its trusted lanes' (results.json
                # measured_clearance_m); an untrusted lane's number is listed
                # in the CSV with its doubt but is never the network's lowest
                trusted = [ln["clearance_m"] for ln in s.get("lanes", []) if ln.get("trusted", True)]
                measured = s.get("measured_clearance_m", min(trusted) if trusted else None)
                if measured is not None:
                    mins.append(measured)
                elif s.get("lanes"):
                    info["unmeasured"] += 1
                for lane in s.get("lanes", []):
                    info["untrusted"] += not lane.get("trusted", True)
                    rows.append({
                        "session": res.get("session", ""), "session_dir": r.session_dir,
                        "structure": s["id"], "kind": s["kind"], "name": s.get("name", ""),
                        "start_chainage_m": s["start_chainage_m"],
                        "end_chainage_m": s["end_chainage_m"], "lane": lane["lane"],
                        "clearance_m": lane["clearance_m"], "uncertainty_m": lane["uncertainty_m"],
                        "chainage_m": lane["chainage_m"], "from_start_m": lane["from_start_m"],
                        "offset_from_left_border_m": lane["offset_from_left_border_m"],
                        "sensor": lane["sensor"],
                        "posted_clearance_m": s.get("posted_clearance_m", ""),
                        "below_posted": bool(s.get("below_posted", False)),
                        # a thin part like one seen would leave this much less (may_be_lower)
                        "may_be_lower_by_m": (lane.get("may_be_lower") or {}).get("by_m", ""),
                        "trusted": bool(lane.get("trusted", True)),
                        "doubt": lane.get("doubt", ""),
                        "without": ";".join(lane.get("without") or []),
                        "measured_clearance_m": "" if measured is None else measured,
                        "partial": info["partial"],
                        "lane_count_doubt": "; ".join(s.get("lane_count_doubt") or []),
                        "kind_doubt": s.get("kind_doubt") or "",
                    })
            info["min_clearance_m"] = min(mins) if mins else None
        sessions.append(info)
    with open(out / "network_structures.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=_CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    (out / "index.html").write_text(_index_html(out, sessions), encoding="utf-8")


def _index_html(out: Path, sessions: list[dict]) -> str:
    esc = html.escape
    trs = []
    for s in sessions:
        rel = os.path.relpath(s["dir"], out)
        report = Path(s["dir"]) / "report.html"
        link = (f'<a href="{esc(rel)}/report.html">{esc(s["session"] or rel)}</a>'
                if report.is_file() else esc(s["session"] or rel))
        if not s["ok"]:
            status = f'<span class="bad">failed: {esc(s["error"])}</span>'
        else:
            notes = []
            if s["below_posted"]:
                notes.append(f'<span class="bad">{s["below_posted"]} below posted</span>')
            if s["partial"]:
                miss = ", ".join(s["missing_sensors"]) or "part of a stream"
                notes.append(f'<span class="bad">PARTIAL: without {esc(miss)}</span>')
            if s["unmeasured"]:
                notes.append(f'<span class="bad">{s["unmeasured"]} structure(s) without a trusted lane</span>')
            if s["untrusted"]:
                notes.append(f'{s["untrusted"]} lane(s) not trusted')
            if s["lane_count_doubt"]:
                notes.append(f'lane count not fixed under {s["lane_count_doubt"]} structure(s)')
            status = "; ".join(notes) or "ok"
        dist = "" if s["distance_m"] is None else f'{s["distance_m"]:.1f}'
        mn = "" if s["min_clearance_m"] is None else f'{s["min_clearance_m"]:.3f}'
        trs.append(f"<tr><td>{link}</td><td>{esc(s['session_dir'])}</td><td class=n>{dist}</td>"
                   f"<td class=n>{s['structures']}</td><td class=n>{mn}</td><td>{status}</td></tr>")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>ARCS network summary</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:4px 8px}}td.n{{text-align:right}}.bad{{color:#b00;font-weight:bold}}</style>
</head><body><h1>ARCS network summary</h1>
<p>{len(sessions)} sessions. Every structure and lane: <a href="network_structures.csv">network_structures.csv</a>.</p>
<table><tr><th>session</th><th>folder</th><th>distance m</th><th>structures</th><th>lowest clearance m (trusted lanes)</th><th>status</th></tr>
{''.join(trs)}
</table></body></html>
"""


@click.command("batch")
@click.argument("sessions", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--scheduler", default=None, help="Address of an existing Dask scheduler.")
@click.option("--workers", default=2, show_default=True, help="LocalCluster worker processes.")
@click.option("--no-pdf", is_flag=True, help="Skip the PDF reports.")
@click.option("--force", is_flag=True, help="Replace existing per-session results.")
@click.option("--allow-missing", "allow_missing", multiple=True, metavar="SENSOR",
              help="As arcs process: this sensor may deliver nothing or part of the drive "
                   "(results flagged partial). Repeatable.")
@click.option("--allow-partial", is_flag=True,
              help="As arcs process: go on when any stream covers materially less of the drive.")
@click.pass_context
def batch_cmd(ctx, sessions, out, scheduler, workers, no_pdf, force, allow_missing, allow_partial):
    """Process many SESSIONS on Dask and write a network summary."""
    quiet = (ctx.obj or {}).get("quiet", False)
    options = {"pdf": not no_pdf, "force": force, "quiet": True,
               "allow_missing": tuple(allow_missing), "allow_partial": allow_partial}
    results = run_batch(sessions, out, scheduler=scheduler, workers=workers, options=options,
                        progress=not quiet)
    failed = [r for r in results if not r.ok]
    click.echo(f"{len(results) - len(failed)} of {len(results)} sessions processed; "
               f"summary in {out / 'index.html'}", err=True)
    if failed:
        raise ArcsError("; ".join(r.error for r in failed))
