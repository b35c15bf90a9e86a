"""Outputs that cannot be mistaken for complete: every file is written under
``.NAME.partial`` beside its final name and renamed when complete, so an
interrupted or failed write never leaves a truncated file under the final
name (issue 23; ``docs/CONTRACT-EXTENSIONS.md``, "Output folder")."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

__all__ = ["atomic_output", "atomic_write_text", "partial_path"]


def partial_path(path) -> Path:
    """Where an output is written until it is complete: ``.NAME.partial``
    beside it, renamed to ``NAME`` when done (an interrupted or failed
    write never leaves a truncated file under the final name)."""
    path = Path(path)
    return path.with_name(f".{path.name}.partial")


@contextlib.contextmanager
def atomic_output(path, mode: str = "wb", **kw):
    """``open`` of ``path`` written under :func:`partial_path` and renamed
    on success; on any failure the partial file is removed."""
    path = Path(path)
    tmp = partial_path(path)
    try:
        with open(tmp, mode, **kw) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    with atomic_output(path, "w", encoding=encoding) as fh:
        fh.write(text)
    return Path(path)
