"""A campaign's results table: ``DIR/results.sqlite``, one row per finished run.

Why SQLite (stdlib ``sqlite3``) and not Parquet: a campaign writes one small row at a time, as
each run lands, and must survive being killed at any moment. SQLite commits each row atomically
(a killed client leaves the table as of its last commit, never a torn file), and the primary
key ``(plant, run)`` makes "each run exactly once" a property of the table rather than of our
bookkeeping. Parquet files are immutable: appending a row means a new file per run or rewriting
the file, and it needs pyarrow. The only writer is the client process (workers return their
results to it), so SQLite's single-writer model is no limit; the client keeps the campaign
directory on its own disk.

Tables::

    meta(key, value)          "identity": the CampaignSpec JSON, "fingerprint", "runs"
    runs(plant, run, status, record, solve_ms, landed_utc)
        record: JSON of the per-run record (montecarlo_cmd._RECORD_KEYS and status, error,
        wall time, worker); solve_ms: float32 bytes of the run's solve times [ms].
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np

__all__ = ["CampaignStore", "CampaignMismatch", "CampaignError", "TABLE_NAME"]

TABLE_NAME = "results.sqlite"


class CampaignError(RuntimeError):
    """A campaign directory that cannot be used as asked."""


class CampaignMismatch(CampaignError):
    """The campaign directory holds results of a campaign with other parameters."""


def _diff_keys(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    out = []
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict) and k == "randomize":
            out += [f"randomize.{kk}" for kk in _diff_keys(va, vb)]
        elif json.dumps(va, sort_keys=True, default=str) != json.dumps(
            vb, sort_keys=True, default=str
        ):
            out.append(k)
    return out


class CampaignStore:
    """The results table of one campaign directory (single writer: the campaign client)."""

    def __init__(self, path: Path, spec_json: dict):
        self.path = path
        self.spec_json = spec_json
        self._db = sqlite3.connect(path)
        self._db.execute("PRAGMA journal_mode=WAL")

    @classmethod
    def open(cls, out: str | Path, spec) -> CampaignStore:
        """Open (or create) ``out/results.sqlite`` for ``spec`` (a CampaignSpec).

        Raises
        ------
        CampaignMismatch
            If the table was made by a campaign with another identity (base, randomization,
            seed, duration, plants, flight function); the message names what differs.
        """
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / TABLE_NAME
        db = sqlite3.connect(path)
        try:
            with db:
                db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
                db.execute(
                    "CREATE TABLE IF NOT EXISTS runs (plant TEXT NOT NULL, run INTEGER NOT NULL,"
                    " status TEXT NOT NULL, record TEXT NOT NULL, solve_ms BLOB,"
                    " landed_utc TEXT, PRIMARY KEY (plant, run))"
                )
                row = db.execute("SELECT value FROM meta WHERE key = 'fingerprint'").fetchone()
                fp = spec.fingerprint()
                if row is None:
                    db.execute("INSERT INTO meta VALUES ('fingerprint', ?)", (fp,))
                    db.execute(
                        "INSERT INTO meta VALUES ('identity', ?)",
                        (json.dumps(spec.to_json(), default=str),),
                    )
                elif row[0] != fp:
                    old = json.loads(
                        db.execute("SELECT value FROM meta WHERE key = 'identity'").fetchone()[0]
                    )
                    new = json.loads(json.dumps(spec.identity(), default=str))
                    old = {k: old.get(k) for k in new}  # not the name, source or run count
                    what = ", ".join(_diff_keys(old, new)) or "the parameters"
                    raise CampaignMismatch(
                        f"{out}: holds results of another campaign (different {what}); "
                        f"use another --out directory, or rerun with that campaign's parameters"
                    )
                else:  # same campaign: remember the latest run count (--report uses it)
                    d = json.loads(
                        db.execute("SELECT value FROM meta WHERE key = 'identity'").fetchone()[0]
                    )
                    d["runs"] = spec.runs
                    db.execute(
                        "UPDATE meta SET value = ? WHERE key = 'identity'",
                        (json.dumps(d, default=str),),
                    )
                spec_json = json.loads(
                    db.execute("SELECT value FROM meta WHERE key = 'identity'").fetchone()[0]
                )
        finally:
            db.close()
        return cls(path, spec_json)

    @classmethod
    def open_existing(cls, out: str | Path) -> CampaignStore:
        """Open the table of a campaign directory for reading (``--report``)."""
        path = Path(out) / TABLE_NAME
        if not path.is_file():
            raise CampaignError(f"{out}: no {TABLE_NAME} (not a campaign directory)")
        db = sqlite3.connect(path)
        try:
            row = db.execute("SELECT value FROM meta WHERE key = 'identity'").fetchone()
        except sqlite3.DatabaseError as e:
            raise CampaignError(f"{path}: not a campaign results table ({e})") from None
        finally:
            db.close()
        if row is None:
            raise CampaignError(f"{path}: no campaign identity in the table")
        return cls(path, json.loads(row[0]))

    def done(self) -> set[tuple[str, int]]:
        """(plant, run) of every run in the table."""
        return {(p, int(k)) for p, k in self._db.execute("SELECT plant, run FROM runs")}

    def add(self, rec: dict) -> bool:
        """Commit one run's record (``rec["plant"]``, ``rec["run"]``, ...; ``solve_ms`` an
        array). Returns False, and changes nothing, if that run is already in the table."""
        body = {k: v for k, v in rec.items() if k not in ("solve_ms", "files")}
        solve = rec.get("solve_ms")
        blob = None if solve is None else np.asarray(solve, np.float32).tobytes()
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        with self._db:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO runs VALUES (?, ?, ?, ?, ?, ?)",
                (rec["plant"], int(rec["run"]), rec["status"], json.dumps(body), blob, stamp),
            )
        return cur.rowcount == 1

    def records(self) -> list[dict]:
        """Every run's record, sorted by (plant, run), ``solve_ms`` as a float32 array."""
        out = []
        rows = self._db.execute("SELECT record, solve_ms FROM runs ORDER BY plant, run")
        for body, blob in rows:
            rec = json.loads(body)
            rec["solve_ms"] = np.frombuffer(blob, np.float32) if blob is not None else None
            out.append(rec)
        return out

    def count(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM runs").fetchone()[0])

    def close(self) -> None:
        self._db.close()
