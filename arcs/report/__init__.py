"""The survey report and the model/MATLAB exports.

- :func:`write_report` (``arcs report``): report.html and report.pdf from a
  processed output folder, without processing again;
- :mod:`arcs.report.models`: ``write_ply`` / ``write_las`` (and the
  streaming ``PlyWriter`` / ``LasWriter``), ``write_meshes``;
- :mod:`arcs.report.rules`: posted-clearance rule sets (metric, MUTCD);
- :mod:`arcs.report.matlab`: ``.mat`` export and the ``.mat`` recording reader.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from arcs.report.html import ReportOptions

__all__ = ["ReportOptions", "write_report"]

log = logging.getLogger(__name__)


def _clock():
    return time.perf_counter(), time.process_time()


def _lap(timings, name, t0):
    """Add the wall and CPU seconds since ``t0`` to ``timings[name]`` and
    ``timings["cpu_" + name]`` (the pipeline's stage-timing keys)."""
    if timings is not None:
        wall, cpu = _clock()
        timings[name] = timings.get(name, 0.0) + wall - t0[0]
        timings["cpu_" + name] = timings.get("cpu_" + name, 0.0) + cpu - t0[1]
    return _clock()


def write_report(out_dir, options: ReportOptions | None = None, *, timings: dict | None = None,
                 **kwargs) -> dict[str, Path]:
    """Render ``report.html`` (and ``report.pdf``) into a processed folder.

    Parameters
    ----------
    out_dir : path-like
        Folder written by ``arcs process`` (results.json, optional
        quality.json and details/).
    options : ReportOptions, optional
        Rule set, units, PDF on/off...; keyword arguments override fields.
    timings : dict, optional
        Gets the wall and CPU seconds of the stages added (``report``: load,
        figures, 3D renders and report.html; ``pdf``: report.pdf; ``las``:
        model.las), with ``cpu_<stage>`` twins, as ``arcs process`` keeps
        its own.

    Returns
    -------
    dict
        ``{"html": path, "pdf": path, "las": path}`` (what was written).
        ``model.las`` is converted from ``model.ply`` when that is newer.

    Raises
    ------
    ArcsError
        Missing/malformed inputs or a bad option.
    """
    from dataclasses import fields, replace

    from arcs.report.data import load_output
    from arcs.report.html import render_html

    if isinstance(options, dict):
        # arcs process passes its hook options dict: take the fields we know
        # (pdf, rules, units, ...) and ignore the pipeline's own keys
        known = {f.name for f in fields(ReportOptions)}
        options = ReportOptions(**{k: v for k, v in options.items() if k in known})
    opts = replace(options or ReportOptions(), **kwargs)
    opts.rule(), opts.unit()  # validate options before any work
    t = _clock()
    out = Path(out_dir)
    survey = load_output(out, opts.session_dir)
    for w in survey.warnings:
        log.warning("%s", w)
    written = {}
    if opts.las:
        from arcs.io.models import ply_to_las

        ply, las = out / "model.ply", out / "model.las"
        if ply.is_file() and (not las.is_file() or las.stat().st_mtime < ply.stat().st_mtime):
            t = _lap(timings, "report", t)
            ply_to_las(ply, las)
            written["las"] = las
            t = _lap(timings, "las", t)
    from arcs.io.models import atomic_write_text, partial_path

    html = render_html(survey, opts, medium="screen")
    written["html"] = atomic_write_text(out / "report.html", html)
    if opts.pdf:
        from arcs.report.pdf import write_pdf

        # the same figures as report.html (survey.cache), without the viewer
        printed = render_html(survey, opts, medium="print")
        t = _lap(timings, "report", t)
        # written under a partial name, renamed when complete
        tmp = partial_path(out / "report.pdf")
        try:
            write_pdf(printed, tmp)
            os.replace(tmp, out / "report.pdf")
        finally:
            tmp.unlink(missing_ok=True)
        written["pdf"] = out / "report.pdf"
        t = _lap(timings, "pdf", t)
    _lap(timings, "report", t)
    return written
