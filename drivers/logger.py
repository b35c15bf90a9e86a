"""``arcs log``: record a survey session from the live sensors.

``arcs log --config vehicle.toml --out SESSION_DIR`` reads the vehicle
configuration (contract section 3), creates the session folder (never an
existing one), writes ``session.toml`` at once (so that even a killed logger
leaves a session the readers open), copies the DBC, and records each device
in its own thread into its file (contract section 1).  ``logger.json``
beside ``session.toml`` holds the clock anchor, per-device identity and
counters, and the link gaps: ``last_data_ns`` (last data before the link
failed), ``detected_ns``, ``first_data_ns`` (first data after it came back)
and ``lost`` (messages missed, from the device counters).  It is rewritten
whenever a gap opens or closes and at the end.

Stops cleanly on SIGINT / SIGTERM or after ``--duration``.  A write that
fails (disk full, file too large) stops every device cleanly: what was
recorded stays readable, the message names the file, exit status 2.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import click

from arcs import __version__
from arcs.errors import ArcsError, ConfigError
from arcs.session import load_session, load_vehicle_config
from drivers import tomlout
from drivers.can import CanDevice, parse_can_source
from drivers.clock import HostClock
from drivers.device import SinkError, parse_source
from drivers.status import Rates, status_table, summary_lines

__all__ = ["Logger", "log_cmd"]

log = logging.getLogger(__name__)

_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


_RESERVE = 16 << 10     # logger.json keeps this much room for its final rewrite


def _atomic_write(path: Path, text: str, reserve: int = 0) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename; the
    temporary file never stays behind.  ``reserve``: pad the file with
    spaces (JSON whitespace) to at least this many bytes, so that a later
    :func:`_overwrite_in_place` has room without allocating (a full disk)."""
    tmp = path.with_name(f".{path.name}.tmp")
    data = text.encode("utf-8")
    if reserve:
        data += b" " * (max(reserve, 2 * len(data)) - len(data)) + b"\n"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _overwrite_in_place(path: Path, text: str) -> None:
    """Rewrite ``path`` over its own bytes, padded with spaces to its size:
    no new block is needed, so this works on a full disk.  Raises OSError
    when the text is longer than the file."""
    data = text.encode("utf-8")
    with open(path, "r+b") as fh:
        size = os.fstat(fh.fileno()).st_size
        if len(data) + 1 > size:
            raise OSError(28, "no room reserved in the file")
        fh.write(data + b" " * (size - len(data) - 1) + b"\n")
        fh.flush()
        os.fsync(fh.fileno())


class Logger:
    """One recording run.

    Parameters
    ----------
    config : path
        The vehicle configuration (``vehicle.toml``).
    out : path
        The session folder to create.  It must not exist (or be empty).
    session_id, operator, route
        Override the ``[session]`` fields of the written ``session.toml``;
        the id defaults to the folder name.

    :meth:`prepare` checks everything and creates the session; :meth:`run`
    records until :meth:`request_stop` (or the duration) and returns the
    exit status.
    """

    def __init__(self, config, out, *, session_id=None, operator=None, route=None):
        self.config_path = Path(config)
        self.out = Path(out)
        self.session_id = session_id
        self.operator, self.route = operator, route
        self.clock = HostClock()
        self.stop = threading.Event()
        self.devices: list = []
        self.fatal: list[tuple[str, Exception]] = []
        self._lock = threading.Lock()
        self.stop_reason = ""

    # -- preparation ---------------------------------------------------------
    def prepare(self) -> None:
        vc = load_vehicle_config(self.config_path)
        self.vehicle = vc
        where = str(self.config_path)
        plans = []
        for s in vc.sensors:
            w = f"{where}: sensor {s.id!r}"
            if not _SAFE_ID.match(s.id):
                raise ConfigError(f"{w}: the id names the data file; use letters, digits, "
                                  "'.', '_' and '-' only")
            if s.kind == "can-wheel-pulses":
                kw = parse_can_source(s.source, w)
                dbc = (self.config_path.parent / s.odometer.dbc)
                if not dbc.is_file():
                    raise ConfigError(f"{w}: dbc {s.odometer.dbc!r} not found (looked at {dbc})")
                plans.append((s, kw, f"{s.id}.log", dbc))
            else:
                u = parse_source(s.source, w)
                if s.kind == "sick-lmdscandata" and u.scheme != "tcp":
                    raise ConfigError(f"{w}: a CoLa-B scanner needs source = tcp://host:port")
                if u.scheme == "can":
                    raise ConfigError(f"{w}: {s.kind} cannot be read from a CAN bus")
                plans.append((s, u, f"{s.id}.rec", None))
        streams = [f.lower() for _, _, f, _ in plans]
        dbc_names = {d.name.lower() for *_, d in plans if d is not None}
        if len(set(streams)) < len(streams) or dbc_names & set(streams) or \
                dbc_names & {"session.toml", "logger.json"}:
            raise ConfigError(f"{where}: two files of the session would have the same name "
                              f"({', '.join(sorted(streams + list(dbc_names)))})")
        names = [f for _, _, f, _ in plans] + [d.name for *_, d in plans if d is not None]
        created = self._create_folder()
        try:
            dbcs = {}
            for _s, _, _, dbc in plans:
                if dbc is not None and dbc.name not in dbcs:
                    try:
                        shutil.copyfile(dbc, self.out / dbc.name)
                    except OSError as err:
                        raise ArcsError(f"{self.out / dbc.name}: cannot copy the DBC: "
                                        f"{err.strerror}") from None
                    dbcs[dbc.name] = dbc
            for s, src, fname, _dbc in plans:
                self.devices.append(self._device(s, src, self.out / fname))
            self._write_session_toml(plans)
            load_session(self.out)   # what we wrote must be a valid session
            self._write_logger_json()
        except BaseException:
            # Nothing was recorded yet: leave no half-made session behind.
            for d in self.devices:
                d.sink.close()
            for name in set(names) | {"session.toml", "logger.json"}:
                try:
                    (self.out / name).unlink()
                except OSError:
                    pass
            if created:
                try:
                    self.out.rmdir()
                except OSError:
                    pass
            raise

    def _create_folder(self) -> bool:
        """Create the (empty or new) session folder; True if it was created."""
        out = self.out
        existed = out.exists()
        if existed:
            if not out.is_dir():
                raise ConfigError(f"{out}: exists and is not a folder")
            if any(out.iterdir()):
                raise ConfigError(f"{out}: already exists and is not empty; a session is "
                                  "never overwritten: choose a new --out folder")
        try:
            out.mkdir(parents=True, exist_ok=True)
            probe = out / ".arcs-write-test"
            with open(probe, "xb") as fh:
                fh.write(b"x")
            probe.unlink()
        except OSError as err:
            raise ArcsError(f"{out}: cannot write the session folder: "
                            f"{err.strerror or err}") from None
        return not existed

    def _device(self, s, src, path):
        from drivers.sick import SickDevice
        from drivers.xsens import XsensDevice

        try:
            if s.kind == "sick-lmdscandata":
                return SickDevice(s, src, path, self.clock, self.stop, self._on_fatal)
            if s.kind == "xsens-mtdata2":
                return XsensDevice(s, src, path, self.clock, self.stop, self._on_fatal)
            return CanDevice(s, src, path, self.clock, self.stop, self._on_fatal)
        except SinkError as err:
            raise ArcsError(str(err)) from None
        except ConfigError as err:
            raise ConfigError(f"{self.config_path}: {err}") from None

    def _write_session_toml(self, plans) -> None:
        raw = self.vehicle.raw
        sess = dict(raw.get("session", {}))
        sess["id"] = self.session_id or self.out.name
        sess["started_utc"] = _utc(self.clock.anchor_wall_ns)[:-8] + "Z"
        if self.operator is not None:
            sess["operator"] = self.operator
        if self.route is not None:
            sess["route"] = self.route
        sess["recorded_with"] = f"arcs log {__version__}"
        sensors = []
        for s, _, fname, dbc in plans:
            t = {k: v for k, v in s.raw.items() if k != "source"}
            t["file"] = fname
            if dbc is not None:
                t["dbc"] = dbc.name
            sensors.append(t)
        doc = {k: v for k, v in raw.items() if k not in ("session", "sensor")}
        doc = {"session": sess, "sensor": sensors, **doc}
        text = ("# Written by arcs log from " + str(self.config_path.name) + "\n"
                + tomlout.dumps(doc))
        try:
            _atomic_write(self.out / "session.toml", text)
        except OSError as err:
            raise ArcsError(f"{self.out / 'session.toml'}: cannot write: {err.strerror}") from None

    def logger_doc(self) -> dict:
        return {
            "arcs_version": __version__,
            "config": str(self.config_path),
            "started_utc": _utc(self.clock.anchor_wall_ns),
            "clock": self.clock.as_dict(),
            "stopped_utc": _utc(self.clock.now_ns()) if self.stop.is_set() else None,
            "stop_reason": self.stop_reason,
            "devices": {d.sensor.id: {"kind": d.sensor.kind, "source": d.sensor.source,
                                      "file": d.sink.path.name, **d.stats.as_dict()}
                        for d in self.devices},
        }

    def _write_logger_json(self) -> None:
        text = json.dumps(self.logger_doc(), indent=1)
        path = self.out / "logger.json"
        try:
            _atomic_write(path, text, reserve=_RESERVE)
        except OSError as err:
            # a full disk: the file's reserved room takes the new state in
            # place (the final state, stopped_utc, must reach the disk)
            try:
                _overwrite_in_place(path, text)
            except OSError:
                log.warning("%s: cannot update logger.json: %s", self.out, err.strerror)

    # -- running ----------------------------------------------------------------
    def _on_fatal(self, dev, err: Exception) -> None:
        with self._lock:
            self.fatal.append((dev.sensor.id, err))
        self.stop_reason = self.stop_reason or f"{dev.sensor.id}: {err}"
        self.stop.set()

    def request_stop(self, reason: str = "stop requested") -> None:
        self.stop_reason = self.stop_reason or reason
        self.stop.set()

    def run(self, *, duration: float | None = None, status: bool = False) -> int:
        """Record until stopped; returns 0, or raises ArcsError after a clean stop."""
        t0 = time.monotonic()
        for d in self.devices:
            d.start()
        rates = Rates()
        live = None
        if status:
            from rich.console import Console
            from rich.live import Live

            live = Live(console=Console(stderr=True), auto_refresh=False, transient=False)
            live.start()
        last_json = time.monotonic()
        try:
            while not self.stop.is_set():
                self.stop.wait(0.5)
                now = time.monotonic()
                if duration is not None and now - t0 >= duration:
                    self.request_stop(f"duration {duration:g} s reached")
                rates.update(self.devices)
                if live is not None:
                    live.update(status_table(self.devices, rates, self.out, now - t0),
                                refresh=True)
                changed = any(d.changed.is_set() for d in self.devices)
                if changed or now - last_json > 5.0:
                    for d in self.devices:
                        d.changed.clear()
                    self._write_logger_json()
                    last_json = now
        finally:
            self.stop.set()
            for d in self.devices:
                d.join(timeout=8.0)
            if live is not None:
                rates.update(self.devices)
                live.update(status_table(self.devices, rates, self.out, time.monotonic() - t0),
                            refresh=True)
                live.stop()
            self._write_logger_json()
        elapsed = time.monotonic() - t0
        for line in summary_lines(self.devices, elapsed):
            click.echo(line, err=True)
        if self.fatal:
            sid, err = self.fatal[0]
            raise ArcsError(f"{err}; recording stopped, what was recorded in {self.out} "
                            "is intact")
        return 0


@click.command("log")
@click.option("--config", "config", required=True, type=click.Path(dir_okay=False),
              help="Vehicle configuration (vehicle.toml, contract section 3).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Session folder to create (never overwritten).")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds.")
@click.option("--id", "session_id", default=None, help="Session id (default: folder name).")
@click.option("--operator", default=None, help="Operator name for session.toml.")
@click.option("--route", default=None, help="Route description for session.toml.")
@click.option("--quiet", is_flag=True, help="No live status line.")
@click.pass_context
def log_cmd(ctx, config, out, duration, session_id, operator, route, quiet):
    """Record a survey session from the live sensors named in --config.

    Each device is recorded by its own thread into OUT (session.toml, one
    file per sensor, the DBC, logger.json with link gaps); files are flushed
    every 0.25 s and fsync'd every 2 s.  Stop with Ctrl-C (SIGINT), SIGTERM
    or --duration.  Try it without a vehicle: arcs emulate SESSION
    --config-out vehicle.toml, then arcs log --config vehicle.toml --out DIR.
    """
    if duration is not None and duration <= 0:
        raise ConfigError(f"--duration must be positive, found {duration:g}")
    # python-can's socketcand client warns whenever a recv() ends inside a
    # frame, which is normal on a stream; keep real errors only.
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    lg = Logger(config, out, session_id=session_id, operator=operator, route=route)
    lg.prepare()
    quiet = quiet or bool((ctx.obj or {}).get("quiet"))
    status = not quiet and sys.stderr.isatty()

    def _signal(signum, frame):
        if lg.stop.is_set():
            raise KeyboardInterrupt
        lg.request_stop(signal.Signals(signum).name)

    old = {s: signal.signal(s, _signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if not quiet:
            click.echo(f"recording {len(lg.devices)} devices into {lg.out} "
                       f"(Ctrl-C to stop)", err=True)
        lg.run(duration=duration, status=status)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
