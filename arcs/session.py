"""Load and validate ``session.toml`` (contract section 1.3) and the
vehicle configuration ``vehicle.toml`` (contract section 3).

:func:`load_session` returns a :class:`Session`: plain dataclasses with
every field checked for presence, type and unit.  Any problem raises
:class:`~arcs.errors.SessionError` naming the file and the field.
"""

from __future__ import annotations

import datetime as _dt
import difflib
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcs.errors import SessionError

__all__ = [
    "KINDS",
    "ROLES",
    "SensorConfig",
    "OdometerConfig",
    "Posted",
    "RoadFact",
    "Session",
    "load_session",
    "load_vehicle_config",
    "rot_rpy",
]

KINDS = ("sick-lmdscandata", "xsens-mtdata2", "can-wheel-pulses")
ROLES = ("profile", "detail")


def rot_rpy(rpy_rad) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for ``rpy_rad = (roll, pitch, yaw)``.

    The contract's convention for mountings (R_vehicle_from_sensor) and for
    the IMU's Euler angles (R_enu_from_imu).  Accepts shape (3,) or (N, 3);
    returns (3, 3) or (N, 3, 3).
    """
    a = np.asarray(rpy_rad, dtype=float)
    r, p, y = a[..., 0], a[..., 1], a[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    m = np.empty(a.shape[:-1] + (3, 3))
    m[..., 0, 0] = cy * cp
    m[..., 0, 1] = cy * sp * sr - sy * cr
    m[..., 0, 2] = cy * sp * cr + sy * sr
    m[..., 1, 0] = sy * cp
    m[..., 1, 1] = sy * sp * sr + cy * cr
    m[..., 1, 2] = sy * sp * cr - cy * sr
    m[..., 2, 0] = -sp
    m[..., 2, 1] = cp * sr
    m[..., 2, 2] = cp * cr
    return m


@dataclass(frozen=True)
class OdometerConfig:
    """The wheel-pulse odometer model (contract 1.2, CAN odometer)."""

    dbc: str
    pulse_signals: tuple[str, str, str, str]
    counter_modulus: int
    pulses_per_rev: float
    radius_m: float
    radius_per_kpa: float = 0.0
    reference_kpa: float = 0.0
    pressure_signals_kpa: tuple[str, str, str, str] | None = None


@dataclass(frozen=True)
class SensorConfig:
    """One ``[[sensor]]`` table.

    ``file`` (session) or ``source`` (vehicle config) says where the data
    is; ``lever_arm_m`` and ``rpy_deg`` give the mounting in the vehicle
    frame (x forward, y left, z up; origin on the ground under the rear
    axle centre).  ``raw`` keeps the table as written, for tools that carry
    extra fields through.
    """

    id: str
    kind: str
    file: str | None
    source: str | None
    role: str | None
    lever_arm_m: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]
    odometer: OdometerConfig | None = None
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def rotation(self) -> np.ndarray:
        """R_vehicle_from_sensor (3x3)."""
        return rot_rpy(np.radians(self.rpy_deg))


@dataclass(frozen=True)
class Posted:
    """A clearance posted on a sign, to compare with the measured one."""

    name: str
    chainage_m: float
    clearance_m: float


@dataclass(frozen=True)
class RoadFact:
    """What the survey crew wrote down about the road (``[[road]]``, an
    extension: docs/CONTRACT-EXTENSIONS.md): from ``from_chainage_m`` on
    (until the next fact) the road has ``lanes`` lanes of ``lane_width_m``."""

    from_chainage_m: float
    lanes: int
    lane_width_m: float


@dataclass
class Session:
    """A loaded session (or vehicle configuration)."""

    folder: Path
    manifest: Path
    id: str
    started_utc: str
    route: str
    operator: str
    sensors: list[SensorConfig]
    posted: list[Posted]
    raw: dict = field(repr=False)
    road: list[RoadFact] = field(default_factory=list)   # [[road]], sorted by chainage

    def by_kind(self, kind: str) -> list[SensorConfig]:
        return [s for s in self.sensors if s.kind == kind]

    def by_role(self, role: str) -> SensorConfig | None:
        for s in self.sensors:
            if s.kind == "sick-lmdscandata" and s.role == role:
                return s
        return None

    def sensor(self, sensor_id: str) -> SensorConfig:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise SessionError(f"{self.manifest}: no sensor with id {sensor_id!r}")

    def path(self, sensor: SensorConfig) -> Path:
        """The data file of a sensor in a session folder."""
        if sensor.file is None:
            raise SessionError(f"{self.manifest}: sensor {sensor.id!r} has no file")
        return self.folder / sensor.file


class _Fields:
    """Typed access to one TOML table, with errors that name the field."""

    def __init__(self, manifest: Path, where: str, table: dict):
        self.manifest, self.where, self.t = manifest, where, table

    def fail(self, key: str, problem: str) -> SessionError:
        return SessionError(f"{self.manifest}: {self.where}.{key}: {problem}")

    def get(self, key, kind, default=...):
        if key not in self.t:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        v = self.t[key]
        if kind is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise self.fail(key, f"expected a number, found {v!r}")
            return float(v)
        if kind is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.fail(key, f"expected a whole number, found {v!r}")
            return v
        if kind == "time":
            # started_utc written as a TOML date-time instead of a string
            if isinstance(v, _dt.datetime):
                if v.tzinfo is not None:
                    v = v.astimezone(_dt.UTC).replace(tzinfo=None)
                    return v.isoformat() + "Z"
                return v.isoformat()
            kind = str
        if kind is str:
            if not isinstance(v, str):
                raise self.fail(key, f"expected a string, found {v!r}")
            return v
        raise TypeError(kind)

    def vector(self, key, n, default=...):
        if key not in self.t:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        v = self.t[key]
        if (not isinstance(v, list) or len(v) != n or
                any(isinstance(x, bool) or not isinstance(x, (int, float)) or
                    not math.isfinite(x) for x in v)):
            raise self.fail(key, f"expected a list of {n} numbers, found {v!r}")
        return tuple(float(x) for x in v)

    def strings(self, key, n, default=...):
        if key not in self.t:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        v = self.t[key]
        if not isinstance(v, list) or len(v) != n or not all(isinstance(x, str) and x for x in v):
            raise self.fail(key, f"expected a list of {n} strings, found {v!r}")
        return tuple(v)


def _plain_name(f: _Fields, key: str, value: str) -> str:
    """A file name inside the session folder: no separator, no '..'."""
    if (not value or "/" in value or "\\" in value or value in (".", "..") or ".." in value
            or os.sep in value or (os.altsep and os.altsep in value)):
        raise f.fail(key, f"must be a plain file name inside the session folder, found {value!r}")
    return value


_MOUNTED = ("sick-lmdscandata", "xsens-mtdata2")
_SENSOR_KEYS = ("id", "kind", "file", "source", "role", "lever_arm_m", "rpy_deg", "dbc",
                "pulse_signals", "pressure_signals_kpa", "counter_modulus", "pulses_per_rev",
                "radius_m", "radius_per_kpa", "reference_kpa",
                # logger/driver settings (drivers/): live configuration, carried through
                "scan_freq_hz", "angular_resolution_deg", "rssi_bits", "stop_measurement",
                "dead_link_s", "rate_hz", "model",
                # optional calibration: fixed one-way link latency (docs/ARCHITECTURE.md)
                "latency_ms")


# Optional sensor fields whose default (zero mounting, no pressure model)
# would silently give wrong heights if a misspelt key were ignored.
_DEFAULTED = ("role", "lever_arm_m", "rpy_deg", "radius_per_kpa", "reference_kpa",
              "pressure_signals_kpa")
_PREFIXES = {"lever": "lever_arm_m", "rpy": "rpy_deg", "radius": "radius_m or radius_per_kpa",
             "pressure": "pressure_signals_kpa", "reference": "reference_kpa"}


def _check_keys(f: _Fields) -> None:
    """Reject a key that looks like a misspelt defaulted one (``lever_arm``
    for ``lever_arm_m``, ``rpy_rad`` for ``rpy_deg``).  Other unknown keys
    are kept in ``raw``: the format may be extended with new fields."""
    for key in f.t:
        if key in _SENSOR_KEYS:
            continue
        close = difflib.get_close_matches(key, _DEFAULTED, n=1, cutoff=0.8)
        hint = close[0] if close else next(
            (v for k, v in _PREFIXES.items() if key.startswith(k)), None)
        if hint:
            raise f.fail(key, f"unknown field (did you mean {hint!r}?)")


def _odometer(f: _Fields, live: bool) -> OdometerConfig:
    dbc = f.get("dbc", str)
    if not live:
        _plain_name(f, "dbc", dbc)
    modulus = f.get("counter_modulus", int)
    if modulus < 2:
        raise f.fail("counter_modulus", f"must be at least 2, found {modulus}")
    ppr = f.get("pulses_per_rev", float)
    if ppr <= 0:
        raise f.fail("pulses_per_rev", f"must be positive, found {ppr}")
    radius = f.get("radius_m", float)
    if not 0.05 <= radius <= 2.0:
        raise f.fail("radius_m", f"expected a wheel radius in metres (0.05 .. 2), found {radius}")
    per_kpa = f.get("radius_per_kpa", float, 0.0)
    # Rolling radius changes by well under 1 mm per kPa (about 0.06 mm/kPa for
    # a car tyre); more means the value is not in metres per kPa.
    if abs(per_kpa) > 0.001:
        raise f.fail("radius_per_kpa", f"expected metres per kPa (|x| <= 0.001), found {per_kpa}")
    if per_kpa != 0.0 and "reference_kpa" not in f.t:
        raise f.fail("reference_kpa", "missing (needed when radius_per_kpa is not 0)")
    ref = f.get("reference_kpa", float, 0.0)
    if "reference_kpa" in f.t and not 50.0 <= ref <= 2000.0:
        raise f.fail("reference_kpa", f"expected a tyre pressure in kPa (50 .. 2000), found {ref}")
    return OdometerConfig(
        dbc=dbc,
        pulse_signals=f.strings("pulse_signals", 4),
        counter_modulus=modulus,
        pulses_per_rev=ppr,
        radius_m=radius,
        radius_per_kpa=per_kpa,
        reference_kpa=ref,
        pressure_signals_kpa=f.strings("pressure_signals_kpa", 4, None),
    )


def _parse(manifest: Path, folder: Path, doc: dict, *, live: bool) -> Session:
    top = _Fields(manifest, "session", doc.get("session", {}))
    if not isinstance(doc.get("session"), dict):
        raise SessionError(f"{manifest}: [session] table missing")
    sid = top.get("id", str)
    if not sid.strip():
        raise top.fail("id", "is empty")
    sensors_raw = doc.get("sensor", [])
    if not isinstance(sensors_raw, list) or not sensors_raw:
        raise SessionError(f"{manifest}: no [[sensor]] tables")
    sensors: list[SensorConfig] = []
    seen: set[str] = set()
    for i, t in enumerate(sensors_raw):
        if not isinstance(t, dict):
            raise SessionError(f"{manifest}: sensor[{i}] is not a table")
        f = _Fields(manifest, f"sensor[{i}]", t)
        sid_i = f.get("id", str)
        f.where = f"sensor[{i}] ({sid_i})"
        if sid_i in seen:
            raise f.fail("id", f"duplicate sensor id {sid_i!r}")
        seen.add(sid_i)
        kind = f.get("kind", str)
        if kind not in KINDS:
            raise f.fail("kind", f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
        _check_keys(f)
        file = source = None
        if live:
            source = f.get("source", str)
        else:
            file = _plain_name(f, "file", f.get("file", str))
            if not (folder / file).is_file():
                raise f.fail("file", f"file {file!r} not found in {folder}")
        role = f.get("role", str, None)
        if kind == "sick-lmdscandata":
            if role is None:
                role = "profile"
            if role not in ROLES:
                raise f.fail("role", f"expected one of {', '.join(ROLES)}, found {role!r}")
        odo = None
        if kind == "can-wheel-pulses":
            odo = _odometer(f, live)
            if not live and not (folder / odo.dbc).is_file():
                raise f.fail("dbc", f"file {odo.dbc!r} not found in {folder}")
        # A scanner or IMU without its mounting would silently sit at the
        # vehicle origin: every height would be off by the mounting height.
        need = ... if kind in _MOUNTED else (0.0, 0.0, 0.0)
        lever = f.vector("lever_arm_m", 3, need)
        if any(abs(x) > 50 for x in lever):
            raise f.fail("lever_arm_m", f"expected metres (|x| <= 50), found {list(lever)}")
        rpy = f.vector("rpy_deg", 3, need)
        if any(abs(x) > 360 for x in rpy):
            raise f.fail("rpy_deg", f"expected degrees (|x| <= 360), found {list(rpy)}")
        sensors.append(SensorConfig(sid_i, kind, file, source, role, lever, rpy, odo, dict(t)))
    posted = []
    for i, t in enumerate(doc.get("posted", []) or []):
        if not isinstance(t, dict):
            raise SessionError(f"{manifest}: posted[{i}] is not a table")
        f = _Fields(manifest, f"posted[{i}]", t)
        clr = f.get("clearance_m", float)
        if not 0.5 < clr < 30:
            raise f.fail("clearance_m", f"expected metres (0.5 .. 30), found {clr}")
        posted.append(Posted(f.get("name", str, f"posted {i + 1}"), f.get("chainage_m", float), clr))
    return Session(folder, manifest, sid, top.get("started_utc", "time", ""),
                   top.get("route", str, ""), top.get("operator", str, ""), sensors, posted, doc,
                   _road_facts(manifest, doc))


def _road_facts(manifest: Path, doc: dict) -> list[RoadFact]:
    """The optional ``[[road]]`` tables (docs/CONTRACT-EXTENSIONS.md)."""
    raw = doc.get("road", [])
    if not isinstance(raw, list):
        raise SessionError(f"{manifest}: road must be an array of tables ([[road]])")
    facts = []
    for i, t in enumerate(raw):
        if not isinstance(t, dict):
            raise SessionError(f"{manifest}: road[{i}] is not a table")
        f = _Fields(manifest, f"road[{i}]", t)
        for key in t:
            if key not in ("from_chainage_m", "lanes", "lane_width_m", "note"):
                raise f.fail(key, "unknown field (expected from_chainage_m, lanes, lane_width_m, note)")
        s0 = f.get("from_chainage_m", float, 0.0)
        if s0 < 0:
            raise f.fail("from_chainage_m", f"must be 0 or more, found {s0}")
        n = f.get("lanes", int)
        if not 1 <= n <= 12:
            raise f.fail("lanes", f"expected a lane count (1 .. 12), found {n}")
        w = f.get("lane_width_m", float)
        if not 2.0 <= w <= 8.0:
            raise f.fail("lane_width_m", f"expected metres (2 .. 8), found {w}")
        facts.append(RoadFact(s0, n, w))
    facts.sort(key=lambda r: r.from_chainage_m)
    for a, b in zip(facts, facts[1:], strict=False):
        if a.from_chainage_m == b.from_chainage_m:
            raise SessionError(f"{manifest}: two [[road]] tables start at {a.from_chainage_m} m")
    return facts


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise SessionError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as err:
        raise SessionError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise SessionError(f"{path}: not valid TOML: not UTF-8 text") from None
    except OSError as err:
        raise SessionError(f"{path}: cannot read: {err.strerror}") from None


def load_session(folder: str | os.PathLike) -> Session:
    """Load ``<folder>/session.toml`` and check it and the files it names."""
    folder = Path(folder)
    if not folder.exists():
        raise SessionError(f"{folder}: no such session folder")
    if not folder.is_dir():
        raise SessionError(f"{folder}: not a folder (a session is a folder with session.toml)")
    manifest = folder / "session.toml"
    if not manifest.is_file():
        raise SessionError(f"{folder}: no session.toml in this folder")
    return _parse(manifest, folder, _read_toml(manifest), live=False)


def load_vehicle_config(path: str | os.PathLike) -> Session:
    """Load a ``vehicle.toml`` (contract section 3): sensors have ``source``."""
    path = Path(path)
    return _parse(path, path.parent, _read_toml(path), live=True)


def check_stream_kinds(session: Session) -> None:
    """Raise a SessionError when a ``.rec`` file's header says another kind
    of stream than its ``[[sensor]]`` table (the IMU's stream saved under
    the scanner's name would otherwise be read as a scanner)."""
    from arcs.io.rec import RecReader

    for s in session.sensors:
        if s.file is None or Path(s.file).suffix.lower() != ".rec":
            continue
        path = session.path(s)
        if not path.is_file():
            continue                    # the reader names a missing file
        with RecReader(path) as rd:
            kind = rd.header.get("kind")
        if kind != s.kind:
            raise SessionError(f"{path}: the file's header says kind {kind!r}, but session.toml "
                               f"declares sensor {s.id!r} as {s.kind!r}")
