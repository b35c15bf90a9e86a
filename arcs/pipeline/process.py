"""The ``arcs process`` orchestrator (issue 4 item 6, issue 7 items 1-2).

Built for long surveys (hours, billions of beams):

1. *Global small passes*: per-scan times of every scanner without their
   beams (``read_sick_index``; the profile scanner's pass also hands its
   beams to the pitch-against-the-road estimate), the whole IMU and CAN
   streams (a few MB per hour).  From them: clock fits, attitude, odometry,
   the trajectory.
2. *Streaming*: every scanner is decoded chunk by chunk (``iter_sick``,
   reusing the index pass's CRC verdicts) and cut into common time windows
   of ``chunk_seconds``.  For each window each scanner's scans get the
   mixed-pixel mask (H5's hook), are georeferenced, go to the clearance
   analyser (H6's streaming hook) and are appended to the outputs.  Memory
   is bounded by one window plus one reader chunk.

Scans without an echo (a detail scanner sees nothing in most of its scans
outside structures) are left out from the reader on: the mixed-pixel filter
works on each scan alone (``mixed.SCAN_CONTEXT == 0``), and the analyser gets
every scan's beam-0 time and sensor origin separately (``scans=``).  A
filter that declares scan context instead gets ``overlap_scans`` extra scans
on both sides, so that it sees the same neighbours whatever the chunking.

Everything a scan's result depends on is global (clock fit, trajectory) or
inside the scan (or the overlap), so processing in small chunks gives the
same numbers as one chunk, and skipping the empty scans the same as not
skipping them (tests/pipeline/test_process.py checks both).

The orchestrator's parts: :mod:`arcs.pipeline.global_pass` (step 1),
:mod:`arcs.pipeline.scan_stream` (the windows of scans of step 2),
:mod:`arcs.pipeline.outputs` (clearances.csv, details/, points.parquet
rows, model.ply's selection), :mod:`arcs.pipeline.timing`.  The report is
not written here: :mod:`arcs.survey` composes ``arcs process`` from
:func:`process_session` and :func:`arcs.report.write_report`.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from arcs.errors import ArcsError
from arcs.io.atomic import partial_path
from arcs.pipeline import coverage as _cov
from arcs.pipeline.georef import beam_angles, georeference, rows_with_echo, sensor_origins
from arcs.pipeline.global_pass import _global_pass
from arcs.pipeline.outputs import (
    CSV_FIELDS,  # noqa: F401  (re-exported)
    _model_keep,
    _model_points,
    _points_table,
    _write_csv,
    _write_details,
    _write_text,
)
from arcs.pipeline.quality import jsonable
from arcs.pipeline.scan_stream import (
    _ScanStream,
    _ss_concat,  # noqa: F401  (re-exported: tests)
    _ss_slice,
    _ss_take,
)
from arcs.pipeline.timing import _now, _Timer
from arcs.pipeline.types import CLS_NOISE

log = logging.getLogger(__name__)

__all__ = ["ProcessOptions", "ProcessResult", "process_session", "OUTPUT_FILES"]

# files whose presence means "this folder already holds results"
OUTPUT_FILES = ("results.json", "clearances.csv", "model.ply", "points.parquet", "quality.json",
                "report.html", "report.pdf", "model.las")
# present while a run has not finished (or after it failed)
INCOMPLETE_MARKER = "INCOMPLETE.txt"


@dataclass
class ProcessOptions:
    """Options of ``arcs process`` (see :mod:`arcs.survey`)."""

    points: bool = False                # write points.parquet
    pdf: bool = True                    # report.pdf (with the report)
    report: bool = True                 # report.html
    chunk_seconds: float = 10.0         # streaming window, host seconds
    mixed_filter: bool = True
    clearance: bool = True              # run the structure/clearance analyser (H6's stage)
    quiet: bool = False
    force: bool = False                 # overwrite an output folder that holds results
    overlap_scans: int = 8              # context given to the mixed-pixel hook on each side
    reader_chunk_scans: int = 2048
    model_spacing_m: float = 0.5        # model.ply: one scan per sensor every this much chainage
    model_spacing_overhead_m: float = 0.2   # ... and this dense where a scan sees a structure
    skip_empty_scans: bool = True       # scans without an echo are not decoded, filtered or
                                        # georeferenced (same results; False for tests)
    allow_missing: tuple = ()           # sensor ids that may deliver nothing or part of the drive
    allow_partial: bool = False         # any stream may cover materially less of the drive
    extra: dict = field(default_factory=dict)   # passed through to the hooks

    def hook_options(self) -> dict:
        d = dict(self.extra)
        d.update(mixed=self.mixed_filter, pdf=self.pdf, points=self.points, quiet=self.quiet,
                 chunk_seconds=self.chunk_seconds)
        return d


@dataclass
class ProcessResult:
    out_dir: Path
    results: dict
    quality: dict
    timings: dict
    n_points: int
    n_model_points: int


# --------------------------------------------------------------------------
# hooks of other stages (optional while they are being written)
# --------------------------------------------------------------------------

def _optional(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name and module.startswith(err.name):
            log.warning("%s is not available in this build: stage skipped", module)
            return None
        raise


# --------------------------------------------------------------------------
# the orchestrator
# --------------------------------------------------------------------------

def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ArcsError(f"{out}: --out exists and is not a folder")
    if out.is_dir():
        present = [n for n in OUTPUT_FILES if (out / n).exists()]
        # results.json is written last: without it the folder holds only the
        # leftovers of a run that did not finish, which may be replaced
        if (out / "results.json").exists() and not force:
            raise ArcsError(f"{out}: already holds results ({', '.join(present)}); "
                            "use --force to overwrite or choose another --out")
        for n in present:
            (out / n).unlink()
        (out / INCOMPLETE_MARKER).unlink(missing_ok=True)
        for p in out.glob(".*.partial"):
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _progress(quiet: bool):
    if quiet:
        return None
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeRemainingColumn(), console=Console(stderr=True), transient=True)


def process_session(session_dir, out_dir, options: ProcessOptions | None = None,
                    writers=()) -> ProcessResult:
    """Process one session folder into a results folder (contract section 2).

    Parameters
    ----------
    session_dir : path-like
        Session folder with ``session.toml``.
    out_dir : path-like
        Output folder; refused when it already holds results unless
        ``options.force``.
    options : ProcessOptions
    writers : sequence of callables ``writer(out_dir, hook_options, timings)``
        Run in order after results.json is written, inside the run: a
        failure leaves INCOMPLETE.txt as any other, and the seconds a writer
        puts in ``timings`` (a dict) join the stage timings of quality.json.
        ``arcs process`` passes the report's (:func:`arcs.survey.process_session`);
        the pipeline itself never imports :mod:`arcs.report`.

    Returns
    -------
    ProcessResult (results dict, quality dict, per-stage timings in s).
    """
    from arcs.session import load_session

    opts = options or ProcessOptions()
    if not opts.chunk_seconds > 0:
        raise ArcsError(f"--chunk-seconds must be positive, got {opts.chunk_seconds}")
    t_start = _now()
    timer = _Timer()
    session = load_session(session_dir)
    out = Path(out_dir)
    _check_out(out, opts.force)
    # until the run is complete the folder says so; every output is written
    # under a partial name and renamed when complete (issue 23)
    marker = out / INCOMPLETE_MARKER
    marker.write_text(f"arcs process {session.folder} started {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}"
                      " and has not finished: the files in this folder are not a complete result.\n")
    try:
        res = _process(session, out, opts, t_start, timer, tuple(writers))
    except BaseException as err:
        _failed(out, marker, err)
        raise
    marker.unlink(missing_ok=True)
    return res


def _failed(out: Path, marker: Path, err: BaseException) -> None:
    """After a failed run: no partial file, no complete-looking results.json;
    the marker says why (best effort: the disk may be full)."""
    for p in out.glob(".*.partial"):
        p.unlink(missing_ok=True)
    (out / "results.json").unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        with open(marker, "a") as fh:
            fh.write(f"It failed: {type(err).__name__}: {err}\n")


def _process(session, out: Path, opts: ProcessOptions, t_start, timer: _Timer, writers=()) -> ProcessResult:
    from arcs import __version__

    g = _global_pass(session, opts, timer)
    poses, traj = g["poses"], g["traj"]
    # the attitude and odometry samples went into the trajectory: not kept
    # through the drive (on a long survey they are hundreds of MB)
    for k in ("att", "odo", "fits"):
        g.pop(k, None)
    hook_opts = opts.hook_options()

    mixed_mod = _optional("arcs.pipeline.mixed") if opts.mixed_filter else None
    # the implausible-return gate (no echo, outside the range limits,
    # dazzled) is its own filter, switched off with options["implausible"]
    gate_mod = _optional("arcs.pipeline.mixed") if hook_opts.get("implausible", True) else None
    clearance = _optional("arcs.pipeline.clearance") if opts.clearance else None
    analyser = None
    if clearance is not None and hasattr(clearance, "Analyser"):
        analyser = clearance.Analyser(session, traj, hook_opts)
    elif clearance is not None:
        log.warning("arcs.pipeline.clearance has no Analyser: structures skipped")
    models = _optional("arcs.io.models")

    # global windows on the host timeline
    t_lo = min(float(ts[0]) for ts in g["t_scan"].values())
    t_hi = max(float(ts[-1]) for ts in g["t_scan"].values())
    n_win = max(1, int(np.floor((t_hi - t_lo) / opts.chunk_seconds)) + 1)
    edges = t_lo + opts.chunk_seconds * np.arange(n_win + 1)
    edges[-1] = np.inf
    # A mixed-pixel filter without scan context (mixed.SCAN_CONTEXT == 0)
    # filters each scan alone: the windows need no overlap, and scans
    # without an echo can be left out before it, from the reader on (most
    # detail scans outside structures).  The clearance analyser still gets
    # every scan's time and sensor origin (``scans=``) for its coverage.
    ctx = None if mixed_mod is None else getattr(mixed_mod, "SCAN_CONTEXT", None)
    ov = 0 if mixed_mod is None else (max(0, opts.overlap_scans) if ctx is None else int(ctx))
    compact = opts.skip_empty_scans
    skip_read = compact and (mixed_mod is None or ctx == 0)
    cuts, streams, keep_dense, keep_sparse = {}, {}, {}, {}
    for sc in g["scanners"]:
        ts = np.maximum.accumulate(g["t_scan"][sc.id])
        cuts[sc.id] = np.searchsorted(ts, edges, side="left")
        cuts[sc.id][-1] = ts.size
        streams[sc.id] = _ScanStream(session.path(sc), opts.reader_chunk_scans, sc.id, skip_read,
                                     getattr(g["index"][sc.id], "crc_memo", None), g["index"][sc.id])
        ch = poses.chainage(g["t_scan"][sc.id])
        keep_sparse[sc.id] = _model_keep(ch, opts.model_spacing_m)
        keep_dense[sc.id] = _model_keep(ch, opts.model_spacing_overhead_m)

    pq_writer = None
    pq_schema = None
    if opts.points:
        import pyarrow as pa
        import pyarrow.parquet as pq
        pq_schema = pa.schema([("sensor", pa.string()), ("scan", pa.int64()), ("beam", pa.int32()),
                               ("t", pa.float64()), ("x", pa.float64()), ("y", pa.float64()),
                               ("z", pa.float64()), ("range_m", pa.float32()),
                               ("remission", pa.float32()), ("mixed", pa.bool_()), ("cls", pa.uint8())])
        pq_writer = pq.ParquetWriter(partial_path(out / "points.parquet"), pq_schema)
    ply = None
    if models is not None:
        ply = models.PlyWriter(out / "model.ply", comment=f"ARCS {__version__} session {session.id}")
    n_points = n_model = 0
    cfg_by_id = {sc.id: sc for sc in g["scanners"]}
    progress = _progress(opts.quiet)
    task = None
    if progress is not None:
        progress.start()
        task = progress.add_task("georeferencing", total=n_win)
    ok = False
    try:
        for w in range(n_win):
            clouds, scans = {}, {}
            for sid, sc in cfg_by_id.items():
                a, b = int(cuts[sid][w]), int(cuts[sid][w + 1])
                if b <= a:
                    continue
                t = _now()
                idx = g["index"][sid]
                if analyser is not None:
                    t_all = g["t_scan"][sid][a:b]
                    scans[sid] = (t_all, sensor_origins(t_all, poses, sc.lever_arm_m))
                timer.add("georef", t)
                t = _now()
                ext = streams[sid].take(max(0, a - ov), b + ov)
                timer.add("read", t)
                if ext is None or not len(ext):
                    continue
                i0, i1 = np.searchsorted(ext.scan, [a, b])
                core = ext if (i0 == 0 and i1 == len(ext)) else _ss_slice(ext, int(i0), int(i1))
                if not len(core):
                    continue
                t = _now()
                keep = rows_with_echo(core.ranges_mm, core.n_beams) if compact else None
                if keep is not None and keep.all():
                    keep = None
                sub = core if keep is None else _ss_take(core, keep)
                t_sub = g["t_scan"][sid][np.searchsorted(idx.scan, sub.scan)]
                timer.add("georef", t)
                if not len(sub):
                    continue
                bad = mixed = None
                if mixed_mod is not None:
                    t = _now()
                    if ctx == 0:
                        if gate_mod is not None:
                            bad = np.asarray(gate_mod.gate_implausible(sub, sc, hook_opts), dtype=bool)
                        mixed = np.asarray(mixed_mod.flag_mixed(sub, sc, hook_opts, implausible=bad),
                                           dtype=bool)
                    else:
                        # a filter with context sees the neighbours whatever the chunking
                        m = np.asarray(mixed_mod.flag_mixed(ext, sc, hook_opts), dtype=bool)
                        mixed = m[i0:i1] if keep is None else m[i0:i1][keep]
                    timer.add("mixed", t)
                t = _now()
                ang = beam_angles(sub.start_angle_deg, sub.step_deg, sub.ranges_mm.shape[1])
                cloud = georeference(sid, sc.role or "profile", sub.scan, t_sub, sub.ranges_mm, ang,
                                     sub.scan_freq_hz, poses, sc.rotation, sc.lever_arm_m,
                                     rssi=sub.rssi, mixed=mixed)
                # beams past a shorter scan's own count are padding, not echoes
                nb = np.asarray(sub.n_beams)
                if np.any(nb < cloud.valid.shape[1]):
                    cloud.valid &= np.arange(cloud.valid.shape[1])[None, :] < nb[:, None]
                    cloud.mixed &= cloud.valid
                if gate_mod is not None and hasattr(gate_mod, "gate_implausible"):
                    # echoes no scanner produces as measurements (out of range,
                    # dazzled) stay in points.parquet as noise, and nothing
                    # downstream uses them
                    if bad is None:
                        bad = np.asarray(gate_mod.gate_implausible(sub, sc, hook_opts), dtype=bool)
                    cloud.extra["noise"] = _mark_noise(bad, cloud)
                clouds[sid] = cloud
                timer.add("georef", t)
            if analyser is not None and scans:
                t = _now()
                analyser.add_chunk(clouds, scans=scans)
                timer.add("clearance", t)
            if not clouds:
                if task is not None:
                    progress.advance(task)
                continue
            t = _now()
            for c in clouds.values():
                noise = c.extra.get("noise")
                if noise is not None:
                    c.cls[noise] = CLS_NOISE     # whatever a stage did to invalid beams
                if pq_writer is not None:
                    ok = c.valid if noise is None else c.valid | noise
                    if ok.any():
                        n_points += int(ok.sum())
                        pq_writer.write_table(_points_table(c, ok, pq_schema))
            timer.add("write", t)
            t = _now()
            for sid, c in clouds.items():
                if ply is not None:
                    pos = np.searchsorted(g["index"][sid].scan, c.scan)
                    xyz, rem, cls = _model_points(c, keep_sparse[sid][pos], keep_dense[sid][pos])
                    if cls.size:
                        ply.write(xyz, rem, cls)
                        n_model += int(cls.size)
            timer.add("model", t)
            if task is not None:
                progress.advance(task)
        ok = True
    finally:
        if progress is not None:
            progress.stop()
        if pq_writer is not None:
            pq_writer.close()
            if ok:
                os.replace(partial_path(out / "points.parquet"), out / "points.parquet")
        if ply is not None:
            if ok:
                ply.close()
            else:
                ply.abort()

    t = _now()
    structures, details, road_facts = [], None, []
    if analyser is not None:
        analysis = analyser.finish()
        structures = list(getattr(analysis, "structures", []) or [])
        details = getattr(analysis, "details", None)
        road_facts = list(getattr(analysis, "road_facts", []) or [])
    timer.add("clearance", t)
    t = _now()

    # distance: chainage at beam 0 of the last profile scan (as the survey
    # origin is beam 0 of the first one)
    t_end = float(g["t_scan"][g["prof_id"]][-1])
    distance = float(poses.chainage(min(t_end, traj.t[-1])))
    results = {"arcs_version": __version__, "session": session.id,
               "session_dir": str(Path(session.folder).resolve()),
               "distance_m": round(distance, 3), "structures": jsonable(structures)}
    if road_facts:          # [[road]] of session.toml: applied, contradicted (CONTRACT-EXTENSIONS.md)
        results["road_facts"] = jsonable(road_facts)
    _cov.mark_results(results, g["covs"], poses.chainage, (float(traj.t[0]), float(traj.t[-1])))
    quality = g["quality"]
    for sid, st in streams.items():
        quality["streams"][sid]["reader_chunks"] = jsonable(st.stats)
    quality["points"] = {"parquet_rows": n_points, "model_points": n_model}
    quality["chainage_m"] = distance
    _write_details(out, details)
    _write_csv(out / "clearances.csv", results["structures"])
    # per-stage wall and CPU seconds up to here (the report comes after)
    quality["timings"] = {k: round(v, 4) for k, v in timer.t.items()}
    _write_text(out / "quality.json", json.dumps(jsonable(quality), indent=1))
    _write_text(out / "results.json", json.dumps(results, indent=1))
    timer.add("results", t)

    for write in writers:
        rt = {}
        write(out, hook_opts, rt)
        for k, v in rt.items():         # the report's: report, pdf, las (model.las)
            timer.t[k] = timer.t.get(k, 0.0) + v
    timer.add("total", t_start)
    if writers:
        # quality.json with the report's stages too (it was written before them)
        quality["timings"] = {k: round(v, 4) for k, v in timer.t.items()}
        (out / "quality.json").write_text(json.dumps(jsonable(quality), indent=1))
    log.info("processed %s: %.1f m, %d structures in %.1f s", session.id, distance, len(structures),
             timer.t["total"])
    return ProcessResult(out, results, quality, timer.t, n_points, n_model)


def _mark_noise(bad, cloud):
    """Valid beams the implausible gate flags become noise: no longer valid
    nor mixed, class noise.  Returns the noise mask (one pass)."""
    bad = np.ascontiguousarray(bad, dtype=np.bool_)
    if bad.shape != cloud.valid.shape:
        raise ValueError(f"{cloud.sensor}: implausible mask {bad.shape} for a cloud of {cloud.valid.shape}")
    noise = np.empty(bad.shape, np.bool_)
    _mark_noise_kernel(bad, cloud.valid, cloud.mixed, cloud.cls, CLS_NOISE, noise)
    return noise


@numba.njit(cache=True, nogil=True)
def _mark_noise_kernel(bad, valid, mixed, cls, noise_code, noise):      # pragma: no cover - compiled
    for i in range(bad.shape[0]):
        for j in range(bad.shape[1]):
            nz = bad[i, j] and valid[i, j]
            noise[i, j] = nz
            if bad[i, j]:
                valid[i, j] = False
            mixed[i, j] = mixed[i, j] and valid[i, j]
            if nz:
                cls[i, j] = noise_code
