"""Flying a campaign's runs: on a local process pool, or on Dask (a LocalCluster on this machine or
a running cluster), with one results table written as runs land.

The unit of work is ``fly_run(spec, plant, k)``: a worker rebuilds run ``k``'s scenario from the
campaign spec (base document, randomization, seed) and flies it. No scenario is pickled and
sent; the spec goes to the Dask workers once (``scatter``), each task then carries two small
values. A worker returns the run's record and files to the client, which is the only writer:
files first, then the table row (the row is the "done" mark; a run whose row is missing flies
again on the next attempt and overwrites its files).

Exactly once: Dask re-runs the task of a worker that died on another worker; the client gets one
result per future, and the table's primary key (plant, run) would refuse a second row anyway.
A run lost to the infrastructure (a task Dask gave up on, a broken process pool) is not written:
it is reported as missing and the next run of the same command flies it.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import os
import socket
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import as_completed as pool_as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tools.campaign_spec import CampaignSpec
from tools.campaign_store import CampaignError, CampaignStore

log = logging.getLogger(__name__)

__all__ = ["fly_run", "execute", "EngineReport", "Progress", "run_dir", "ENGINES"]

ENGINES = ("local", "dask")

# summary keys copied into the per-run record the aggregate is computed from
RECORD_KEYS = (
    "collisions",
    "collision_pairs",
    "min_separation_m",
    "collision_distance_m",
    "obstacle_intrusions",
    "emergency_events",
    "emergency_steps",
    "time_to_formation_s",
    "deadline_misses",
    "steps",
    "vehicles",
    "duration_s",
    "deadlock_recoveries",
)


def run_dir(out: Path, plant: str, k: int) -> Path:
    """``out/runs/<k>`` for the base's plant, ``out/runs/<plant>/<k>`` in a plant sweep."""
    return out / "runs" / plant / str(k) if plant else out / "runs" / str(k)


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def fly_run(
    spec: CampaignSpec,
    plant: str,
    k: int,
    save_run: bool = False,
    fly: Callable | None = None,
) -> dict:
    """Worker: build run ``k``'s scenario for ``plant``, fly, summarize. Never raises: a failed
    run is a record (status "failed", error, ``files["traceback.txt"]``).

    Returns
    -------
    dict
        The record (``RECORD_KEYS`` of the summary, plant, run, status, sim_seed, error,
        wall_time_s, worker), ``solve_ms`` (float32 array of the run's solve times [ms]) and
        ``files`` {name: str or bytes} for the run directory.
    """
    import json

    rec: dict = {"plant": plant, "run": k, "status": "failed", "worker": _worker_id()}
    files: dict[str, str | bytes] = {}
    t0 = time.perf_counter()
    try:
        from companion.randomize import scenario_toml

        scenario = spec.scenario(plant, k)
        rec["sim_seed"] = scenario.sim.seed
        files["scenario.toml"] = scenario_toml(scenario)
        from companion.team import run_team, summarize

        run = (fly or run_team)(scenario, duration_s=spec.duration_s)
        summary = summarize(run)
        wall = time.perf_counter() - t0
        summary.update({"run": k, "status": "ok", "campaign_seed": spec.seed, "wall_time_s": wall})
        if plant:
            summary["plant"] = plant
        if save_run:
            from tools.sim_cmd import write_run

            with tempfile.TemporaryDirectory(prefix="formation_run_") as tmp:
                write_run(run, summary, Path(tmp))
                for p in Path(tmp).iterdir():
                    files[p.name] = p.read_bytes()
        files["summary.json"] = json.dumps(summary, indent=2) + "\n"
        solved = np.array([[r != "bad_state" for r in row] for row in run.reason], dtype=bool)
        rec.update({key: summary.get(key) for key in RECORD_KEYS})
        rec.update(
            status="ok",
            emergency_any=bool(summary["emergency_events"] > 0),
            solve_ms=run.solve_ms[solved].astype(np.float32) if solved.size else np.zeros(0),
            wall_time_s=wall,
        )
    except Exception as e:  # noqa: BLE001 - a failed run is recorded, the campaign goes on
        err = f"{type(e).__name__}: {e}"
        files["traceback.txt"] = traceback.format_exc()
        files["summary.json"] = (
            json.dumps(
                {"run": k, "status": "failed", "error": err, "campaign_seed": spec.seed}, indent=2
            )
            + "\n"
        )
        rec.update(error=err, wall_time_s=time.perf_counter() - t0)
    rec["files"] = files
    return rec


# ------------------------------------------------------------------------------------ progress


class Progress:
    """Runs done, failures, collisions and ETA on stderr: a tqdm bar if tqdm is installed (the
    ``plots`` extra), else a plain line at most every ``every_s`` seconds and at the end."""

    def __init__(
        self, total: int, initial: int, desc: str, enabled: bool = True, every_s: float = 5.0
    ):
        self.total, self.n, self.desc = total, initial, desc
        self.initial = initial
        self.failed = self.collided = 0
        self.enabled = enabled
        self.every_s = every_s
        self._t0 = time.monotonic()
        self._last = -1e9
        self._bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(
                    total=total, initial=initial, desc=desc, unit="run", file=sys.stderr
                )

    def update(self, rec: dict) -> None:
        self.n += 1
        self.failed += rec["status"] != "ok"
        self.collided += bool(rec.get("collisions"))
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.set_postfix(failed=self.failed, collided=self.collided, refresh=False)
            self._bar.update(1)
            return
        now = time.monotonic()
        if now - self._last >= self.every_s or self.n >= self.total:
            self._last = now
            print(self.line(now), file=sys.stderr, flush=True)

    def line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        flown = self.n - self.initial
        left = self.total - self.n
        if flown > 0 and left > 0:
            eta_s = (now - self._t0) / flown * left
            eta = f"ETA {int(eta_s // 60)}m{int(eta_s % 60):02d}s"
        else:
            eta = "ETA n/a" if left else "done"
        return (
            f"{self.desc}: {self.n}/{self.total} runs, {self.failed} failed, "
            f"{self.collided} collided, {eta}"
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


# ------------------------------------------------------------------------------------- engines


@dataclass
class EngineReport:
    """What one ``execute`` did: runs landed (written), runs lost (plant, run, error)."""

    engine: str
    workers: int
    landed: int = 0
    duplicates: int = 0
    lost: list[tuple[str, int, str]] = field(default_factory=list)
    wall_s: float = 0.0


def _land(out: Path, store: CampaignStore, rec: dict) -> bool:
    d = run_dir(out, rec["plant"], rec["run"])
    d.mkdir(parents=True, exist_ok=True)
    files = rec.get("files") or {}
    if "traceback.txt" not in files:
        (d / "traceback.txt").unlink(missing_ok=True)
    for name, content in files.items():
        if isinstance(content, bytes):
            (d / name).write_bytes(content)
        else:
            (d / name).write_text(content)
    return store.add(rec)


def execute(
    spec: CampaignSpec,
    store: CampaignStore,
    out: Path,
    todo: Iterable[tuple[str, int]],
    *,
    engine: str = "local",
    jobs: int | None = None,
    scheduler: str | None = None,
    save_runs: bool = False,
    fly: Callable | None = None,
    on_result: Callable[[dict], None] | None = None,
) -> EngineReport:
    """Fly the (plant, run) pairs of ``todo`` and write each into ``store`` as it lands.

    Parameters
    ----------
    engine : "local" or "dask"
    jobs : int, optional
        local: worker processes (default ``os.cpu_count()``; 1 flies in this process). dask
        without ``scheduler``: LocalCluster workers (one thread each). Ignored with a scheduler.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``), or a scheduler file path.
    fly : callable, optional
        The flight (default :func:`companion.team.run_team`); module-level, importable by the
        workers (it is sent by reference).
    on_result : callable(record), optional
        Called in this process after each run is written.
    """
    todo = list(todo)
    t0 = time.perf_counter()
    if engine not in ENGINES:
        raise CampaignError(f"engine: expected one of {ENGINES}, got {engine!r}")
    if not todo:  # nothing missing: no pool or cluster to start
        return EngineReport(engine, 0)
    if engine == "local":
        rep = _execute_local(spec, store, out, todo, jobs, save_runs, fly, on_result)
    elif engine == "dask":
        rep = _execute_dask(spec, store, out, todo, jobs, scheduler, save_runs, fly, on_result)
    else:
        raise CampaignError(f"engine: expected one of {ENGINES}, got {engine!r}")
    rep.wall_s = time.perf_counter() - t0
    return rep


def _landed(rep: EngineReport, out, store, rec, on_result) -> None:
    if _land(out, store, rec):
        rep.landed += 1
    else:
        rep.duplicates += 1
        log.warning("run %s/%d landed twice; kept the first", rec["plant"], rec["run"])
    if on_result is not None:
        on_result(rec)


def _execute_local(spec, store, out, todo, jobs, save_runs, fly, on_result) -> EngineReport:
    jobs = max(1, min(jobs or os.cpu_count() or 1, max(len(todo), 1)))
    rep = EngineReport("local", jobs)
    if jobs == 1:
        for plant, k in todo:
            _landed(rep, out, store, fly_run(spec, plant, k, save_runs, fly), on_result)
        return rep
    # forkserver: workers do not inherit this process's threads (tqdm, HiGHS, sqlite)
    ctx = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futs = {pool.submit(fly_run, spec, p, k, save_runs, fly): (p, k) for p, k in todo}
        for f in pool_as_completed(futs):
            try:
                rec = f.result()
            except Exception as e:  # noqa: BLE001 - a worker died (BrokenProcessPool): lost
                p, k = futs[f]
                rep.lost.append((p, k, f"{type(e).__name__}: {e}"))
                continue
            _landed(rep, out, store, rec, on_result)
    return rep


def _dask_client(jobs: int | None, scheduler: str | None):
    try:
        from distributed import Client, LocalCluster
    except ImportError as e:
        raise CampaignError(
            f"--engine dask needs dask.distributed: pip install 'formation[campaign]' ({e})"
        ) from None
    if scheduler:
        if scheduler.endswith(".json") and not os.path.isfile(scheduler):
            raise CampaignError(f"--scheduler: no scheduler file {scheduler}")
        try:
            if scheduler.endswith(".json") or os.path.isfile(scheduler):
                return Client(scheduler_file=scheduler, timeout="20s"), None
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError, ValueError) as e:
            raise CampaignError(f"cannot reach the Dask scheduler at {scheduler} ({e})") from None
    n = max(1, jobs or os.cpu_count() or 1)
    # loopback only, no dashboard: nothing of this machine is exposed to the network
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        # its HTTP server (health, metrics) would take :8787 if free: a random loopback port
        scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
        silence_logs=logging.ERROR,
    )
    return Client(cluster), cluster


def _execute_dask(spec, store, out, todo, jobs, scheduler, save_runs, fly, on_result):
    from distributed import as_completed

    client, cluster = _dask_client(jobs, scheduler)
    try:
        info = client.scheduler_info()
        workers = len(info.get("workers", {}))
        rep = EngineReport("dask", workers)
        if not todo:
            return rep
        if not workers:
            log.warning("the Dask scheduler has no workers yet: the runs wait for some to join")
        threads = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()) or 1
        try:
            spec_f = client.scatter(spec, broadcast=True)
        except Exception as e:  # noqa: BLE001 - a worker could not unpickle it: no formation
            raise CampaignError(
                f"the Dask workers cannot load the campaign spec ({type(e).__name__}: {e}); "
                "they must import the same formation as this client (install it on every "
                "worker, or start them with PYTHONPATH set to this checkout)"
            ) from None
        fp = spec.fingerprint()[:12]
        pending = iter(todo)
        where: dict[str, tuple[str, int]] = {}

        def submit(p: str, k: int):
            key = f"formation-run-{fp}-{p or 'base'}-{k}"
            where[key] = (p, k)
            return client.submit(fly_run, spec_f, p, k, save_runs, fly, key=key)

        # a bounded window of tasks in flight: a 100,000-run campaign is not 100,000 futures
        window = max(4 * threads, 16)
        first = [submit(p, k) for p, k in itertools.islice(pending, window)]
        ac = as_completed(first)
        for fut in ac:
            p, k = where.pop(fut.key)
            try:
                rec = fut.result()
            except Exception as e:  # noqa: BLE001 - Dask gave up (KilledWorker...): lost
                rep.lost.append((p, k, f"{type(e).__name__}: {e}"))
            else:
                _landed(rep, out, store, rec, on_result)
            fut.release()
            nxt = next(pending, None)
            if nxt is not None:
                ac.add(submit(*nxt))
        return rep
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
