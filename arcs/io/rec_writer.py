"""The ``.rec`` writer (contract section 1.1; layout in :mod:`arcs.io.rec`):
the logger, the simulator and the tests record streams with it."""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

from arcs.io.rec_format import _FILE_HEAD, _REC_HEAD, MAGIC, MAX_PAYLOAD


class RecWriter:
    """Write a ``.rec`` file.

    Parameters
    ----------
    path
        The file to create.  An existing file is never overwritten
        (``FileExistsError``) unless ``overwrite=True``.
    sensor, kind, source
        Header fields; ``extra`` adds more header fields.

    ``write(t_ns, payload)`` appends one record; ``flush()`` pushes to the
    OS; ``sync()`` also fsyncs.
    """

    def __init__(self, path: str | os.PathLike, sensor: str, kind: str, source: str = "",
                 *, extra: dict | None = None, overwrite: bool = False):
        self.path = Path(path)
        header = {"sensor": sensor, "kind": kind, "source": source, **(extra or {})}
        raw = json.dumps(header, sort_keys=True).encode("utf-8")
        self._f = open(self.path, "wb" if overwrite else "xb")
        self._f.write(_FILE_HEAD.pack(MAGIC, len(raw)) + raw)
        self.records = 0
        self.bytes = 0

    def write(self, t_ns: int, payload: bytes) -> None:
        n = len(payload)
        if not 1 <= n <= MAX_PAYLOAD:
            raise ValueError(f"payload length {n} outside 1..{MAX_PAYLOAD}")
        self._f.write(_REC_HEAD.pack(int(t_ns), n, zlib.crc32(payload)) + payload)
        self.records += 1
        self.bytes += n

    def flush(self) -> None:
        self._f.flush()

    def sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> RecWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
