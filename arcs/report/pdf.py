"""report.pdf: the print rendering of the report template through WeasyPrint.

WeasyPrint lays out the same HTML with the ``@media print`` rules of
``arcs/report/templates/report.css`` (A4, running header, "Page n of m" footer).  Figures
are inline SVG (vector in the PDF); the 3D view is a pyvista render
embedded at 1400 px over the text width (about 200 dpi on A4).
"""

from __future__ import annotations

import logging
from pathlib import Path

from arcs.errors import ArcsError

__all__ = ["write_pdf"]

log = logging.getLogger(__name__)


def write_pdf(html: str, path, base_url=None) -> Path:
    """Render an HTML string (``medium="print"``) to a PDF file.

    Parameters
    ----------
    html : str
        Self-contained HTML (no external resources are fetched: WeasyPrint's
        URL fetcher is restricted to ``data:`` URIs).
    path : path-like
        Output PDF.
    """
    import weasyprint

    # the report is self-contained: allow data: URIs only, never the network or disk
    fetcher = weasyprint.urls.URLFetcher(allowed_protocols={"data"}, fail_on_errors=False)

    path = Path(path)
    # WeasyPrint logs every unsupported CSS property as a warning; keep ours quiet
    logging.getLogger("weasyprint").setLevel(logging.ERROR)
    logging.getLogger("fontTools").setLevel(logging.ERROR)
    try:
        weasyprint.HTML(string=html, base_url=str(base_url or path.parent),
                        url_fetcher=fetcher).write_pdf(str(path))
    except OSError as err:
        raise ArcsError(f"{path}: cannot write PDF: {err.strerror or err}") from None
    return path
