"""``arcs process SESSION --out DIR``: the survey of one session, composed.

The pipeline (:func:`arcs.pipeline.process.process_session`: readers, stages,
results.json, clearances.csv, model.ply) and then the report
(:func:`arcs.report.write_report`: report.html, report.pdf, model.las) in the
same output folder.  The composition lives here, outside both packages, so
that :mod:`arcs.pipeline` imports nothing from :mod:`arcs.report`.  The report
runs inside the pipeline's run (as one of its ``writers``): a failed report
leaves INCOMPLETE.txt like any failed stage, and its timings go to
quality.json beside the stages'.
"""

from __future__ import annotations

import errno as _errno

import click

__all__ = ["process_session", "write_report", "process_cmd"]

_ENV_ERRNOS = {_errno.ENOSPC, _errno.EDQUOT, _errno.EROFS, _errno.EACCES, _errno.EIO, _errno.ENOENT}


def write_report(out_dir, hook_options: dict, timings: dict) -> None:
    """The report of a processed folder (a ``writer`` of
    :func:`arcs.pipeline.process.process_session`)."""
    from arcs.report import write_report as _write_report

    _write_report(out_dir, hook_options, timings=timings)


def process_session(session_dir, out_dir, options=None):
    """:func:`arcs.pipeline.process.process_session`, then the report when
    ``options.report`` (the default): what ``arcs process`` does."""
    from arcs.pipeline.process import ProcessOptions
    from arcs.pipeline.process import process_session as _process_session

    opts = options or ProcessOptions()
    return _process_session(session_dir, out_dir, opts, writers=(write_report,) if opts.report else ())


@click.command("process")
@click.argument("session", type=click.Path(file_okay=False, path_type=str))
@click.option("--out", "out", required=True, type=click.Path(path_type=str),
              help="Output folder (created; refused if it already holds results).")
@click.option("--points", is_flag=True, help="Also write points.parquet (every echo).")
@click.option("--no-pdf", is_flag=True, help="Write report.html but not report.pdf.")
@click.option("--no-report", is_flag=True, help="Write no report at all.")
@click.option("--chunk-seconds", type=float, default=10.0, show_default=True,
              help="Length of the streaming time window, seconds.")
@click.option("--no-mixed-filter", is_flag=True, help="Keep mixed pixels (no EKF/reflectivity filter).")
@click.option("--model-spacing", type=float, default=0.5, show_default=True,
              help="model.ply: one scan per scanner every this many metres (0.2 m under structures).")
@click.option("--force", is_flag=True, help="Overwrite results already in --out.")
@click.option("--allow-missing", "allow_missing", multiple=True, metavar="SENSOR",
              help="Go on when sensor SENSOR (its id in session.toml) delivers no data or only "
                   "part of the drive; the outputs then say so and mark every clearance "
                   "computed without it.  Repeatable.")
@click.option("--allow-partial", is_flag=True,
              help="Go on when a stream covers materially less of the drive than the others "
                   "(cut short, long gaps); the missing stretches are marked in the outputs.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.pass_context
def process_cmd(ctx, session, out, points, no_pdf, no_report, chunk_seconds, no_mixed_filter,
                model_spacing, force, allow_missing, allow_partial, quiet):
    """Process a recorded SESSION folder into clearances, a 3D model and a report."""
    from arcs.errors import ArcsError
    from arcs.pipeline.memory import tune_for_streaming
    from arcs.pipeline.process import ProcessOptions

    tune_for_streaming()
    quiet = quiet or bool((ctx.obj or {}).get("quiet"))
    if not model_spacing > 0:
        raise ArcsError(f"--model-spacing must be positive, got {model_spacing}")
    opts = ProcessOptions(points=points, pdf=not no_pdf and not no_report, report=not no_report,
                          chunk_seconds=chunk_seconds, mixed_filter=not no_mixed_filter,
                          quiet=quiet, force=force, model_spacing_m=model_spacing,
                          model_spacing_overhead_m=min(0.2, model_spacing),
                          allow_missing=tuple(allow_missing), allow_partial=allow_partial)
    try:
        res = process_session(session, out, opts)
    except OSError as err:
        # the machine, not the input: a full disk, a read-only or vanished
        # output folder.  One line naming where, no traceback.
        if err.errno not in _ENV_ERRNOS:
            raise
        where = err.filename or out
        rest = "the outputs there are incomplete (see INCOMPLETE.txt)" if str(where) == str(out) else \
            f"the outputs in {out} are incomplete"
        raise ArcsError(f"{where}: {err.strerror or err}; {rest}") from None
    if not quiet:
        n = len(res.results["structures"])
        click.echo(f"{res.results['session']}: {res.results['distance_m']:.1f} m, {n} structure(s), "
                   f"{res.timings.get('total', 0):.1f} s -> {res.out_dir}", err=True)
    if res.results.get("partial"):
        # loud, and last: the results are not those of a complete session
        miss = sorted({m["sensor"] for m in res.results.get("missing", [])})
        click.echo(f"arcs: warning: PARTIAL results: data missing from {', '.join(miss)} "
                   "(results.json 'missing'; clearances computed without them are marked 'without')",
                   err=True)
