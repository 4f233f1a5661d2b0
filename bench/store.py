"""The crash-safe measurement store (SQLite, WAL, one transaction per completed point).

Layout (schema version :data:`SCHEMA_VERSION`):

``meta``
    key/value pairs: schema version, campaign name and sha256, package version, creation time,
    the factor names (JSON).
``campaign``
    one row: campaign name, the campaign file's text, its sha256, package version, created.
``factors``
    name, order, low, high, unit.
``operating_points``
    op_id, speed_rpm, torque_nm, weight.
``points``
    one row per plan point: point_id, op_id, run order, stage, speed_rpm, torque_nm, the
    target factor settings (JSON), status (pending | running | done | infeasible | unstable |
    failed), attempts, applied settings (JSON), the boundary = last safe setting of an
    infeasible point (JSON), reason, wall and sim times.
``results``
    measured means and spreads (point_id, signal, mean, sd).
``evidence``
    the steady-state evidence of each point (JSON).
``limit_events``
    point_id, attempt, sim time, signal, level, side, value, threshold, kind (trip/reset).
``traces``
    per point and channel the samples as zlib-compressed little-endian float32 (time as
    float64).

Durability: ``journal_mode=WAL`` and ``synchronous=FULL``; a point's status, results,
evidence, limit events and trace are written in ONE transaction (:meth:`Store.commit_point`),
so a crash (even SIGKILL) leaves either the whole point or nothing. The store file itself is
created atomically (written to a temporary file, then renamed).
"""

from __future__ import annotations

import datetime as _dt
import functools
import glob
import json
import logging
import math
import os
import sqlite3
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pandas as pd

from bench.settings import CampaignRecord, FactorRange
from plant import __version__ as _VERSION
from plant.errors import StoreError
from plant.signals import MEASURED as _MEASURED

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
#: How long a command waits for a store another process holds locked before giving up.
BUSY_TIMEOUT_S = 5.0
STATUSES: tuple[str, ...] = ("pending", "running", "done", "infeasible", "unstable", "failed")
#: Statuses that are final (not run again on resume).
FINAL: tuple[str, ...] = ("done", "infeasible", "unstable", "failed")

_SCHEMA = """
CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE campaign(
    id INTEGER PRIMARY KEY CHECK (id = 1), name TEXT NOT NULL, text TEXT NOT NULL,
    sha256 TEXT NOT NULL, package_version TEXT NOT NULL, created TEXT NOT NULL);
CREATE TABLE factors(
    name TEXT PRIMARY KEY, ord INTEGER NOT NULL, low REAL, high REAL, unit TEXT);
CREATE TABLE operating_points(
    op_id INTEGER PRIMARY KEY, speed_rpm REAL NOT NULL, torque_nm REAL NOT NULL,
    weight REAL NOT NULL);
CREATE TABLE points(
    point_id INTEGER PRIMARY KEY, op_id INTEGER NOT NULL, run_order INTEGER NOT NULL,
    stage INTEGER NOT NULL DEFAULT 0, speed_rpm REAL NOT NULL, torque_nm REAL NOT NULL,
    target TEXT NOT NULL,
    status TEXT NOT NULL DEFAULT 'pending' CHECK (status IN
        ('pending','running','done','infeasible','unstable','failed')),
    attempts INTEGER NOT NULL DEFAULT 0, applied TEXT, boundary TEXT, reason TEXT,
    started TEXT, finished TEXT, sim_start_s REAL, sim_end_s REAL);
CREATE INDEX points_order ON points(run_order);
CREATE TABLE results(
    point_id INTEGER NOT NULL REFERENCES points(point_id), signal TEXT NOT NULL,
    mean REAL, sd REAL, PRIMARY KEY(point_id, signal)) WITHOUT ROWID;
CREATE TABLE evidence(point_id INTEGER PRIMARY KEY REFERENCES points(point_id),
    data TEXT NOT NULL);
CREATE TABLE limit_events(
    id INTEGER PRIMARY KEY AUTOINCREMENT, point_id INTEGER, attempt INTEGER,
    time_s REAL NOT NULL, signal TEXT NOT NULL, level TEXT NOT NULL, side TEXT NOT NULL,
    value REAL NOT NULL, threshold REAL NOT NULL, kind TEXT NOT NULL, wall TEXT NOT NULL);
CREATE TABLE traces(
    point_id INTEGER NOT NULL REFERENCES points(point_id), channel TEXT NOT NULL,
    dtype TEXT NOT NULL, n INTEGER NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY(point_id, channel));
"""


class BadStore(StoreError, ValueError):
    """The store file is missing, is not a store, is damaged, or belongs to another campaign
    (bad input: the CLI exits 2)."""


class StoreBusy(BadStore):
    """Another process holds the store locked for longer than :data:`BUSY_TIMEOUT_S`."""


_F = TypeVar("_F", bound=Callable[..., Any])


def _sqlite_error(path: Path, exc: sqlite3.Error) -> StoreError:
    """The project's error for an sqlite error on the store at ``path``."""
    msg = str(exc)
    if "locked" in msg or "busy" in msg:
        return StoreBusy(
            f"store {str(path)!r} is locked by another process (a bench run or a tool writing "
            f"it); gave up after {BUSY_TIMEOUT_S:g} s: try again when it has finished"
        )
    if isinstance(exc, sqlite3.DatabaseError) and (
        "malformed" in msg or "not a database" in msg or "no such" in msg
    ):
        return BadStore(f"store {str(path)!r} is damaged or not a bench store ({msg})")
    return StoreError(f"store {str(path)!r}: {msg}")


def _translated(method: _F) -> _F:
    """Let sqlite errors of a :class:`Store` method reach the caller as the project's."""

    @functools.wraps(method)
    def wrapper(self: Store, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.Error as exc:
            raise _sqlite_error(self.path, exc) from exc

    return wrapper  # type: ignore[return-value]


def _sweep_dead_temps(path: Path) -> list[Path]:
    """Remove the ``.NAME.<pid>.tmp`` files a killed :meth:`Store.create` left beside
    ``path`` (those of a process that is no longer alive)."""
    removed = []
    for q in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        pid = q.name[len(path.name) + 2 : -len(".tmp")]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # its writer is still at work
        except ProcessLookupError:
            pass
        except OSError:  # alive, another user's
            continue
        try:
            q.unlink()
        except OSError:
            continue
        log.info("removed %s (left by a killed store creation)", q)
        removed.append(q)
    return removed


def _writer_files(path: Path) -> bool:
    """Whether a writer's ``-wal`` or ``-journal`` file lies beside the store."""
    return any(os.path.exists(f"{path}{suffix}") for suffix in ("-wal", "-journal"))


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _finite_or_none(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass
class PointRecord:
    """Everything committed for one completed point (one transaction).

    Attributes
    ----------
    point_id : int
    status : {"done", "infeasible", "unstable", "failed"}
    applied : dict
        Factor settings in force at the end (the target for a measured point).
    boundary : dict or None
        Last safe setting reached (infeasible points).
    reason : str
        Why the point ended that way (empty for measured points).
    means, spreads : dict
        Measured means and standard deviations per signal (measured points only).
    evidence : dict
        Steady-state evidence and approach history.
    events : list of dict
        Limit events (``time_s, signal, level, side, value, threshold, kind``) of the attempt.
    trace : dict of str to ndarray
        Per channel samples (``time_s`` included).
    sim_start_s, sim_end_s : float
        Sim time at start and end of the point.
    """

    point_id: int
    status: str
    applied: dict[str, float] = field(default_factory=dict)
    boundary: dict[str, float] | None = None
    reason: str = ""
    means: dict[str, float] = field(default_factory=dict)
    spreads: dict[str, float] = field(default_factory=dict)
    evidence: dict[str, Any] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    trace: dict[str, np.ndarray] = field(default_factory=dict)
    sim_start_s: float = math.nan
    sim_end_s: float = math.nan


def encode_channel(values: np.ndarray, *, channel: str = "") -> tuple[str, int, bytes]:
    """Pack one channel compactly: (dtype, n, zlib-compressed little-endian bytes)."""
    dtype = "<f8" if channel == "time_s" else "<f4"
    arr = np.ascontiguousarray(np.asarray(values, dtype=dtype))
    return dtype, int(arr.size), zlib.compress(arr.tobytes(), 6)


def decode_channel(dtype: str, n: int, data: bytes) -> np.ndarray:
    """Inverse of :func:`encode_channel`."""
    arr = np.frombuffer(zlib.decompress(data), dtype=dtype)
    if arr.size != n:
        raise StoreError(f"trace channel has {arr.size} samples, header says {n}")
    return arr.astype(np.float64)


def _plan_frames(plan: Any) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    if isinstance(plan, pd.DataFrame):
        return plan, None
    points = getattr(plan, "points", None)
    if not isinstance(points, pd.DataFrame):
        raise StoreError("plan must be a plans Plan (with .points) or a DataFrame of points")
    ops = getattr(plan, "operating_points", None)
    return points, ops if isinstance(ops, pd.DataFrame) else None


def _campaign_info(campaign: CampaignRecord) -> tuple[str, str, list[FactorRange]]:
    if not isinstance(campaign, CampaignRecord):
        raise StoreError(
            f"campaign must be a bench.settings.CampaignRecord, got {type(campaign).__name__}"
        )
    return campaign.name, campaign.sha256, list(campaign.factors)


def _fill_new(
    conn: sqlite3.Connection, campaign: CampaignRecord, points: pd.DataFrame, ops: pd.DataFrame
) -> None:
    """Write the schema and a new store's campaign, factors, operating points and plan
    points (one transaction, committed by the caller)."""
    name, sha, factors = _campaign_info(campaign)
    factor_names = [f.name for f in factors]
    conn.executescript(_SCHEMA)
    created = _now()
    conn.execute("BEGIN")
    meta = {
        "schema_version": str(SCHEMA_VERSION),
        "name": name,
        "campaign_sha256": sha,
        "package_version": _VERSION,
        "created": created,
        "factors": json.dumps(factor_names),
    }
    conn.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
    conn.execute(
        "INSERT INTO campaign VALUES (1, ?, ?, ?, ?, ?)",
        (name, campaign.text, sha, _VERSION, created),
    )
    for i, f in enumerate(factors):
        conn.execute(
            "INSERT INTO factors VALUES (?, ?, ?, ?, ?)",
            (f.name, i, _finite_or_none(f.low), _finite_or_none(f.high), f.unit),
        )
    conn.executemany(
        "INSERT INTO operating_points VALUES (?, ?, ?, ?)",
        [
            (
                int(r.op_id),
                float(r.speed_rpm),
                float(r.torque_nm),
                float(getattr(r, "weight", 1.0)),
            )
            for r in ops.itertuples(index=False)
        ],
    )
    order_col = "order" if "order" in points.columns else None
    rows = []
    for i, r in enumerate(points.to_dict("records")):
        target = {f: float(r[f]) for f in factor_names}
        rows.append(
            (
                int(r["point_id"]),
                int(r["op_id"]),
                int(r[order_col]) if order_col else i,
                int(r.get("stage", 0) or 0),
                float(r["speed_rpm"]),
                float(r["torque_nm"]),
                json.dumps(target),
            )
        )
    conn.executemany(
        "INSERT INTO points(point_id, op_id, run_order, stage, speed_rpm, torque_nm, "
        "target) VALUES (?, ?, ?, ?, ?, ?, ?)",
        rows,
    )


class Store:
    """A campaign's measurement store.

    Use :meth:`create` for a new store and :meth:`open` for an existing one; the object is a
    context manager that closes the connection.

    Parameters
    ----------
    conn : sqlite3.Connection
        Open connection (use the class methods).
    path : pathlib.Path
        File of the store.
    readonly : bool
        Whether writes are refused.
    """

    def __init__(self, conn: sqlite3.Connection, path: Path, *, readonly: bool) -> None:
        self._conn = conn
        self.path = path
        self.readonly = readonly
        self._immutable = False

    # ------------------------------------------------------------------ opening
    @staticmethod
    def _connect(path: Path, *, readonly: bool) -> tuple[sqlite3.Connection, bool]:
        """Open ``path``; returns the connection and whether it is an immutable read.

        A read-only look at a store no process is writing (no ``-wal`` / ``-journal`` file
        beside it) opens it ``immutable``: sqlite then creates no ``-wal`` / ``-shm`` files
        (nor needs a writable directory). A store being written is read through sqlite's
        normal read-only WAL protocol (the files beside it are the writer's).
        """
        if readonly:
            uri = f"{path.resolve().as_uri()}?mode=ro"
            immutable = not _writer_files(path)
            if immutable:
                uri += "&immutable=1"
            conn = sqlite3.connect(
                uri,
                uri=True,
                isolation_level=None,
                check_same_thread=False,
                timeout=BUSY_TIMEOUT_S,
            )
        else:
            immutable = False
            conn = sqlite3.connect(
                str(path), isolation_level=None, check_same_thread=False, timeout=BUSY_TIMEOUT_S
            )
        try:
            conn.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_S * 1000)}")
            if not readonly:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
                # a store another process holds locked is reported now, before any work
                conn.execute("BEGIN IMMEDIATE")
                conn.execute("ROLLBACK")
            conn.execute("PRAGMA foreign_keys=ON")
        except BaseException:
            conn.close()
            raise
        return conn, immutable

    @classmethod
    def open(cls, path: str | os.PathLike[str], readonly: bool = False) -> Store:
        """Open an existing store (``readonly``: without writing anything, see
        :meth:`_connect`).

        Raises
        ------
        BadStore
            If the file does not exist, is not a store, or has another schema version.
        StoreBusy
            If another process holds it locked for longer than :data:`BUSY_TIMEOUT_S`.
        """
        p = Path(path)
        if not p.is_file():
            raise BadStore(f"store {str(p)!r} does not exist")
        conn = None
        try:
            conn, immutable = cls._connect(p, readonly=readonly)
            rows = dict(conn.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.Error as exc:
            if conn is not None:
                conn.close()
            err = _sqlite_error(p, exc)
            if isinstance(err, StoreBusy):
                raise err from None
            raise BadStore(f"{p}: not a bench store ({exc})") from None
        version = rows.get("schema_version")
        if version != str(SCHEMA_VERSION):
            conn.close()
            raise BadStore(
                f"{p}: store schema version {version}, this toolkit reads {SCHEMA_VERSION}"
            )
        store = cls(conn, p, readonly=readonly)
        store._immutable = immutable
        return store

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        campaign: CampaignRecord,
        plan: Any,
        *,
        force_new: bool = False,
    ) -> Store:
        """Create a new store for ``campaign`` and ``plan`` (atomically).

        Parameters
        ----------
        path : path-like
            Store file.
        campaign : CampaignRecord
            Name, hash, factors and source text of the campaign.
        plan : plans.plan.Plan or DataFrame
            Plan points (point_id, op_id, speed_rpm, torque_nm, one column per factor, stage,
            order) and optionally ``operating_points``.
        force_new : bool
            Replace an existing store (it is renamed to ``<path>.bak``).

        Raises
        ------
        StoreError
            If the store exists and ``force_new`` is not set, or the plan is unusable.
        """
        p = Path(path)
        factor_names = [f.name for f in _campaign_info(campaign)[2]]
        if p.exists():
            if not force_new:
                raise BadStore(f"store {str(p)!r} already exists (use --force-new to replace it)")
            backup = p.with_name(p.name + ".bak")
            for suffix in ("", "-wal", "-shm"):
                old = Path(str(p) + suffix)
                if old.exists():
                    os.replace(old, str(backup) + suffix)
            log.warning("replaced existing store; the old one is %s", backup)
        points, ops = _plan_frames(plan)
        missing = [
            c
            for c in ("point_id", "op_id", "speed_rpm", "torque_nm", *factor_names)
            if c not in points.columns
        ]
        if missing:
            raise StoreError(f"plan lacks columns {missing}")
        if points["point_id"].duplicated().any():
            dup = points.loc[points["point_id"].duplicated(), "point_id"].tolist()
            raise StoreError(f"plan has duplicate point ids {dup[:10]}")
        if ops is None:
            ops = (
                points.groupby("op_id", sort=True)[["speed_rpm", "torque_nm"]]
                .first()
                .reset_index()
                .assign(weight=1.0)
            )
        p.parent.mkdir(parents=True, exist_ok=True)
        _sweep_dead_temps(p)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        if tmp.exists():
            tmp.unlink()
        conn = sqlite3.connect(str(tmp), isolation_level=None)
        try:
            _fill_new(conn, campaign, points, ops)
            conn.execute("COMMIT")
            conn.close()
            os.replace(tmp, p)
        except BaseException:
            conn.close()
            if tmp.exists():
                tmp.unlink()
            raise
        log.info("created store %s (%d points)", p, len(points))
        return cls.open(p)

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None  # type: ignore[assignment]

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ reading
    def _q(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        if self._conn is None:
            raise StoreError(f"store {self.path} is closed")
        if self._immutable and _writer_files(self.path):
            # a writer started since the store was opened: an immutable read could see a
            # page of its checkpoint half written; read through sqlite's WAL protocol now
            self._conn.close()
            self._conn, self._immutable = self._connect(self.path, readonly=True)
        try:
            return self._conn.execute(sql, args).fetchall()
        except sqlite3.Error as exc:
            raise _sqlite_error(self.path, exc) from exc

    def _json(self, text: str | None, what: str, *, numbers: bool = True) -> Any:
        """A JSON column's value ({} for NULL), checked: a dict (of numbers or null when
        ``numbers``); :class:`BadStore` naming the store, the row and the column if not."""
        if text is None or text == "":
            return {}
        try:
            value = json.loads(text)
        except (TypeError, ValueError) as exc:
            raise BadStore(
                f"store {str(self.path)!r} is damaged: {what} is not valid JSON ({exc}; "
                f"starts {str(text)[:40]!r})"
            ) from None
        ok = isinstance(value, dict) and (
            not numbers
            or all(
                v is None or (isinstance(v, int | float) and not isinstance(v, bool))
                for v in value.values()
            )
        )
        if not ok:
            want = "an object of numbers" if numbers else "an object"
            raise BadStore(
                f"store {str(self.path)!r} is damaged: {what} is not {want} "
                f"(starts {str(text)[:40]!r})"
            )
        return {k: (math.nan if v is None else v) for k, v in value.items()} if numbers else value

    def meta(self) -> dict[str, Any]:
        """Campaign metadata: name, campaign_sha256 (also ``hash``), package_version,
        created, schema_version, factors (list)."""
        rows = dict(self._q("SELECT key, value FROM meta"))
        out: dict[str, Any] = dict(rows)
        try:
            factors = json.loads(rows.get("factors", "[]"))
        except (TypeError, ValueError):
            factors = None
        if not isinstance(factors, list) or not all(isinstance(f, str) for f in factors):
            raise BadStore(
                f"store {str(self.path)!r} is damaged: meta 'factors' is not a JSON list of "
                f"names ({str(rows.get('factors'))[:40]!r})"
            )
        out["factors"] = factors
        out["hash"] = rows.get("campaign_sha256", "")
        out["schema_version"] = int(rows.get("schema_version", 0))
        return out

    def campaign_text(self) -> str:
        """The campaign file's text as stored."""
        return str(self._q("SELECT text FROM campaign WHERE id = 1")[0][0])

    def factor_names(self) -> list[str]:
        """Factor names in campaign order."""
        return [r[0] for r in self._q("SELECT name FROM factors ORDER BY ord")]

    def operating_points(self) -> pd.DataFrame:
        """Operating points: op_id, speed_rpm, torque_nm, weight."""
        rows = self._q(
            "SELECT op_id, speed_rpm, torque_nm, weight FROM operating_points ORDER BY op_id"
        )
        return pd.DataFrame(rows, columns=["op_id", "speed_rpm", "torque_nm", "weight"])

    def points(self) -> pd.DataFrame:
        """Plan points with status: point_id, op_id, order, stage, speed_rpm, torque_nm,
        one column per factor (target), status, attempts, reason."""
        factors = self.factor_names()
        rows = self._q(
            "SELECT point_id, op_id, run_order, stage, speed_rpm, torque_nm, target, "
            "status, attempts, reason FROM points ORDER BY run_order, point_id"
        )
        recs = []
        for r in rows:
            target = self._json(r[6], f"point {r[0]}, column points.target")
            rec = {
                "point_id": r[0],
                "op_id": r[1],
                "order": r[2],
                "stage": r[3],
                "speed_rpm": r[4],
                "torque_nm": r[5],
            }
            rec.update({f: target.get(f, math.nan) for f in factors})
            rec.update({"status": r[7], "attempts": r[8], "reason": r[9] or ""})
            recs.append(rec)
        cols = [
            "point_id",
            "op_id",
            "order",
            "stage",
            "speed_rpm",
            "torque_nm",
            *factors,
            "status",
            "attempts",
            "reason",
        ]
        return pd.DataFrame(recs, columns=cols)

    def measurements(self) -> pd.DataFrame:
        """One row per plan point with settings and measured means/spreads.

        Columns: point_id, op_id, status, attempts, speed_rpm, torque_nm (the operating point),
        each factor's setting (applied for measured points, the planned target for the
        others), reason, stage,
        order, ``boundary_<factor>`` (last safe setting of infeasible points, else NaN), then
        for every measured signal ``S`` the mean ``S`` and spread ``S_sd``. A measured signal
        whose name is already a column (``speed_rpm``, ``torque_nm``, a factor) is given as
        ``S_meas`` (mean) and ``S_sd`` (spread).
        """
        factors = self.factor_names()
        rows = self._q(
            "SELECT point_id, op_id, status, attempts, speed_rpm, torque_nm, target, "
            "applied, boundary, reason, stage, run_order FROM points "
            "ORDER BY run_order, point_id"
        )
        base_cols = [
            "point_id",
            "op_id",
            "status",
            "attempts",
            "speed_rpm",
            "torque_nm",
            *factors,
            "reason",
            "stage",
            "order",
            *[f"boundary_{f}" for f in factors],
        ]
        recs = []
        for r in rows:
            target = self._json(r[6], f"point {r[0]}, column points.target")
            applied = self._json(r[7], f"point {r[0]}, column points.applied")
            boundary = self._json(r[8], f"point {r[0]}, column points.boundary")
            rec: dict[str, Any] = {
                "point_id": r[0],
                "op_id": r[1],
                "status": r[2],
                "attempts": r[3],
                "speed_rpm": r[4],
                "torque_nm": r[5],
            }
            # measured points: the setting applied (= target); others: the planned target
            src = applied if r[2] == "done" and applied else target
            for f in factors:
                rec[f] = src.get(f, target.get(f, math.nan))
            rec.update({"reason": r[9] or "", "stage": r[10], "order": r[11]})
            for f in factors:
                rec[f"boundary_{f}"] = boundary.get(f, math.nan)
            recs.append(rec)
        frame = pd.DataFrame(recs, columns=base_cols)
        res = self._q("SELECT point_id, signal, mean, sd FROM results")
        long = pd.DataFrame(res, columns=["point_id", "signal", "mean", "sd"])
        seen = list(dict.fromkeys(long["signal"]))
        signals = [s for s in _MEASURED if s in seen or not seen] + [
            s for s in seen if s not in _MEASURED
        ]
        means = long.pivot(index="point_id", columns="signal", values="mean").reindex(
            columns=signals
        )
        sds = long.pivot(index="point_id", columns="signal", values="sd").reindex(columns=signals)
        taken = set(base_cols)
        means.columns = [f"{s}_meas" if s in taken else s for s in signals]
        sds.columns = [f"{s}_sd" for s in signals]
        wide = pd.concat([means, sds], axis=1)
        ordered = []
        for s, m in zip(signals, means.columns, strict=True):
            ordered += [m, f"{s}_sd"]
        wide = wide[ordered].reset_index()
        out = frame.merge(wide, on="point_id", how="left")
        return out.astype({c: float for c in ordered})

    def counts(self) -> dict[str, int]:
        """Number of points per status (every status present, zeros included)."""
        out = dict.fromkeys(STATUSES, 0)
        for status, n in self._q("SELECT status, COUNT(*) FROM points GROUP BY status"):
            out[status] = int(n)
        out["total"] = sum(out[s] for s in STATUSES)
        return out

    def limit_events(self, point_id: int | None = None) -> pd.DataFrame:
        """Logged limit events (point_id, attempt, time_s, signal, level, side, value,
        threshold, kind, wall), in order."""
        sql = (
            "SELECT point_id, attempt, time_s, signal, level, side, value, threshold, kind, "
            "wall FROM limit_events"
        )
        args: tuple[Any, ...] = ()
        if point_id is not None:
            sql += " WHERE point_id = ?"
            args = (int(point_id),)
        rows = self._q(sql + " ORDER BY id", args)
        return pd.DataFrame(
            rows,
            columns=[
                "point_id",
                "attempt",
                "time_s",
                "signal",
                "level",
                "side",
                "value",
                "threshold",
                "kind",
                "wall",
            ],
        )

    def evidence(self, point_id: int) -> dict[str, Any]:
        """Steady-state evidence and approach history of a point ({} if none)."""
        rows = self._q("SELECT data FROM evidence WHERE point_id = ?", (int(point_id),))
        if not rows:
            return {}
        return self._json(rows[0][0], f"point {point_id}, column evidence.data", numbers=False)

    def trace(self, point_id: int) -> pd.DataFrame:
        """The recorded trace of a point: ``time_s`` and one column per channel."""
        rows = self._q(
            "SELECT channel, dtype, n, data FROM traces WHERE point_id = ?", (int(point_id),)
        )
        cols = {}
        for ch, dt, n, data in rows:
            try:
                cols[ch] = decode_channel(dt, n, data)
            except (StoreError, zlib.error, TypeError, ValueError) as exc:
                raise BadStore(
                    f"store {str(self.path)!r} is damaged: point {point_id}, trace channel "
                    f"{ch!r}: {exc}"
                ) from None
        if not cols:
            return pd.DataFrame({"time_s": np.array([], dtype=float)})
        order = ["time_s", *sorted(c for c in cols if c != "time_s")]
        return pd.DataFrame({c: cols[c] for c in order if c in cols})

    def traced_points(self) -> list[int]:
        """Point ids that have a trace, in run order."""
        return [
            r[0]
            for r in self._q(
                "SELECT DISTINCT t.point_id FROM traces t JOIN points p USING(point_id) "
                "ORDER BY p.run_order, t.point_id"
            )
        ]

    def point_times(self) -> pd.DataFrame:
        """Wall-clock and simulation times of every point: point_id, started, finished (UTC
        ISO text or None), sim_start_s, sim_end_s."""
        rows = self._q(
            "SELECT point_id, started, finished, sim_start_s, sim_end_s FROM points "
            "ORDER BY run_order, point_id"
        )
        cols = ["point_id", "started", "finished", "sim_start_s", "sim_end_s"]
        return pd.DataFrame(rows, columns=cols)

    def last_events(self, n: int = 10) -> pd.DataFrame:
        """The ``n`` most recent limit events."""
        frame = self.limit_events()
        return frame.tail(n).reset_index(drop=True)

    def integrity_check(self) -> str:
        """Result of ``PRAGMA integrity_check`` (``"ok"`` when sound)."""
        return str(self._q("PRAGMA integrity_check")[0][0])

    # ------------------------------------------------------------------ writing
    def _write(self) -> sqlite3.Connection:
        if self.readonly:
            raise StoreError(f"store {self.path} is open read-only")
        if self._conn is None:
            raise StoreError(f"store {self.path} is closed")
        return self._conn

    def check_campaign(self, campaign: CampaignRecord, plan: Any | None = None) -> None:
        """Refuse a campaign (and plan) other than the one this store was made for.

        Raises
        ------
        StoreError
            If the campaign file's hash differs, or the plan's points or settings differ.
        """
        _name, sha, factors = _campaign_info(campaign)
        meta = self.meta()
        if meta.get("campaign_sha256") != sha:
            raise BadStore(
                f"store {self.path} belongs to another campaign file (campaign "
                f"{meta.get('name')!r}, sha256 {str(meta.get('campaign_sha256'))[:12]}...; this "
                f"file {sha[:12]}...); use --force-new to start a new store"
            )
        if plan is None:
            return
        points, _ = _plan_frames(plan)
        stored = self.points().set_index("point_id")
        ids = set(points["point_id"].astype(int))
        if ids != set(stored.index):
            raise BadStore(
                f"store {self.path} holds another plan ({len(stored)} points, "
                f"this plan {len(points)}); use --force-new to start anew"
            )
        fac = [f.name for f in factors]
        mine = points.set_index("point_id").loc[stored.index, fac].to_numpy(dtype=float)
        theirs = stored[fac].to_numpy(dtype=float)
        if not np.allclose(mine, theirs, rtol=1e-9, atol=1e-9, equal_nan=True):
            raise BadStore(
                f"store {self.path} holds another plan (same point ids, other "
                "settings); use --force-new to start anew"
            )

    @_translated
    def todo(self, max_attempts: int) -> list[int]:
        """Prepare a (re)run and return the point ids still to run, in plan order.

        Done, infeasible, unstable and failed points are kept; a point left ``running`` by an
        interrupted run is retried while it has fewer than ``max_attempts`` attempts, else it
        is marked failed (in one transaction).
        """
        conn = self._write()
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute(
                "UPDATE points SET status = 'failed', reason = 'interrupted ' || attempts || "
                "' times (retries exhausted)', finished = ? WHERE status = 'running' AND "
                "attempts >= ?",
                (_now(), int(max_attempts)),
            )
            rows = conn.execute(
                "SELECT point_id FROM points WHERE status IN "
                "('pending', 'running') ORDER BY run_order, point_id"
            ).fetchall()
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return [int(r[0]) for r in rows]

    def point(self, point_id: int) -> dict[str, Any]:
        """One plan point: op_id, speed_rpm, torque_nm, target (dict), status, attempts."""
        rows = self._q(
            "SELECT op_id, speed_rpm, torque_nm, target, status, attempts, run_order "
            "FROM points WHERE point_id = ?",
            (int(point_id),),
        )
        if not rows:
            raise StoreError(f"store {self.path} has no point {point_id}")
        r = rows[0]
        return {
            "point_id": int(point_id),
            "op_id": r[0],
            "speed_rpm": r[1],
            "torque_nm": r[2],
            "target": self._json(r[3], f"point {point_id}, column points.target"),
            "status": r[4],
            "attempts": r[5],
            "order": r[6],
        }

    @_translated
    def mark_running(self, point_id: int, sim_time_s: float | None = None) -> int:
        """Mark a point running and count the attempt; returns the attempt number."""
        conn = self._write()
        conn.execute("BEGIN IMMEDIATE")
        try:
            cur = conn.execute(
                "UPDATE points SET status = 'running', attempts = attempts + 1, started = ?, "
                "sim_start_s = ? WHERE point_id = ? AND status IN ('pending', 'running')",
                (_now(), _finite_or_none(sim_time_s), int(point_id)),
            )
            if cur.rowcount != 1:
                raise StoreError(f"point {point_id} is not pending or running")
            attempts = conn.execute(
                "SELECT attempts FROM points WHERE point_id = ?", (int(point_id),)
            ).fetchone()[0]
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return int(attempts)

    @_translated
    def commit_point(
        self, rec: PointRecord, *, attempt: int | None = None, claim: bool = False
    ) -> None:
        """Write a completed point in ONE transaction (status, results, evidence, events,
        trace).

        Parameters
        ----------
        rec : PointRecord
            The final record.
        attempt : int, optional
            The attempt that made it (logged with the events; the point's attempt count is
            raised to it).
        claim : bool
            Also accept a point that is still ``pending`` (a point run elsewhere, e.g. on a
            worker, is committed without having been marked running here).

        Raises
        ------
        StoreError
            For a status that is not final, or a point that is not running (nor pending,
            with ``claim``), e.g. one already committed.
        """
        if rec.status not in FINAL:
            raise StoreError(f"point {rec.point_id}: cannot commit status {rec.status!r}")
        conn = self._write()
        pid = int(rec.point_id)
        conn.execute("BEGIN IMMEDIATE")
        try:
            cur = conn.execute(
                "UPDATE points SET status = ?, applied = ?, boundary = ?, reason = ?, "
                "finished = ?, sim_start_s = COALESCE(?, sim_start_s), sim_end_s = ?, "
                "attempts = MAX(attempts, ?) WHERE point_id = ? AND status IN (?, ?)",
                (
                    rec.status,
                    json.dumps({k: float(v) for k, v in rec.applied.items()}),
                    json.dumps({k: float(v) for k, v in rec.boundary.items()})
                    if rec.boundary is not None
                    else None,
                    rec.reason,
                    _now(),
                    _finite_or_none(rec.sim_start_s),
                    _finite_or_none(rec.sim_end_s),
                    int(attempt) if attempt is not None else 0,
                    pid,
                    "running",
                    "pending" if claim else "running",
                ),
            )
            if cur.rowcount != 1:
                raise StoreError(f"point {pid} is not running (not marked, or already committed)")
            conn.execute("DELETE FROM results WHERE point_id = ?", (pid,))
            conn.executemany(
                "INSERT INTO results VALUES (?, ?, ?, ?)",
                [
                    (pid, s, _finite_or_none(m), _finite_or_none(rec.spreads.get(s)))
                    for s, m in rec.means.items()
                ],
            )
            conn.execute(
                "INSERT OR REPLACE INTO evidence VALUES (?, ?)",
                (pid, json.dumps(rec.evidence, default=_json_default, allow_nan=True)),
            )
            wall = _now()
            conn.executemany(
                "INSERT INTO limit_events(point_id, attempt, time_s, signal, level, side, "
                "value, threshold, kind, wall) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (
                        pid,
                        attempt,
                        float(e["time_s"]),
                        e["signal"],
                        e["level"],
                        e["side"],
                        float(e["value"]),
                        float(e["threshold"]),
                        e.get("kind", "trip"),
                        wall,
                    )
                    for e in rec.events
                ],
            )
            conn.execute("DELETE FROM traces WHERE point_id = ?", (pid,))
            conn.executemany(
                "INSERT INTO traces VALUES (?, ?, ?, ?, ?)",
                [(pid, ch, *encode_channel(v, channel=ch)) for ch, v in rec.trace.items()],
            )
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    @_translated
    def release_running(self, point_ids: Iterable[int] | None = None) -> None:
        """Put ``running`` points back to ``pending`` without counting the attempt (used when
        a run stops cleanly mid-point, e.g. a lost link; the attempt count is kept)."""
        conn = self._write()
        conn.execute("BEGIN IMMEDIATE")
        try:
            if point_ids is None:
                conn.execute("UPDATE points SET status = 'pending' WHERE status = 'running'")
            else:
                conn.executemany(
                    "UPDATE points SET status = 'pending' WHERE point_id = ? AND "
                    "status = 'running'",
                    [(int(p),) for p in point_ids],
                )
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Mapping):
        return dict(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
