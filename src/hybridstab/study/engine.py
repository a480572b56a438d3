"""The studies' engine: independent tasks on ``dask.distributed``, results appended to a
JSON-lines file as each finishes (a killed study resumes from it).

:func:`connect` gives a client of a running scheduler (``tcp://HOST:PORT`` or
``$DASK_SCHEDULER_ADDRESS``, probed first so that an unreachable one fails in one line) or
of a new ``LocalCluster`` of single-threaded worker processes, one per core. A results file
is a header line (``format``, the settings) and one JSON record per line, each flushed and
synced to disk as written; :func:`read_records` drops a last line cut short by a kill.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

#: Seconds to reach a scheduler, and to wait for its first worker.
CONNECT_TIMEOUT = 5.0
WORKER_TIMEOUT = 60.0


class StudyError(ValueError):
    """A study cannot run as asked (one line: which input, what is wrong)."""


def one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}".rstrip(": ")


def differences(old: Mapping, new: Mapping) -> str:
    keys = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    return ", ".join(f"{k} {json.dumps(old.get(k))} ≠ {json.dumps(new.get(k))}" for k in keys)


def append_record(fh, record: Mapping) -> None:
    fh.write(json.dumps(record, allow_nan=False) + "\n")
    fh.flush()
    os.fsync(fh.fileno())


def read_records(path: Path, fmt: str) -> tuple[dict | None, list[tuple[int, dict]], int]:
    """(header, [(line number, record)], bytes of whole lines) of a results file of format
    ``fmt``; a last line cut short (a study killed while writing it) is left out."""
    raw = path.read_bytes()
    end = raw.rfind(b"\n") + 1
    lines = raw[:end].decode("utf-8", "replace").splitlines()
    header, records = None, []
    for number, line in enumerate(lines, start=1):
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise StudyError(f"{path}: line {number}: not valid JSON ({exc.msg})") from None
        if number == 1:
            if not isinstance(data, dict) or data.get("format") != fmt:
                raise StudyError(f"{path}: line 1: expected a {fmt!r} header")
            header = data
        elif isinstance(data, dict):
            records.append((number, data))
        else:
            raise StudyError(f"{path}: line {number}: expected a JSON object")
    return header, records, end


def open_results(
    path: Path, header: Mapping, resume: bool, restart: bool
) -> list[tuple[int, dict]]:
    """The records a results file already holds for ``header``'s settings (``resume``),
    or a new file with ``header`` as its first line. Refuses a file that holds results
    unless ``resume`` (same settings only) or ``restart``; a last line cut short by a kill
    is cut off the file."""
    settings = header["settings"]
    if path.is_file() and not restart:
        old, records, end = read_records(path, header["format"])
        if old is not None and (resume or records):
            if not resume:
                raise StudyError(
                    f"{path}: holds {len(records)} results of an earlier study; pass "
                    "--resume to continue it or --restart to start over"
                )
            if old.get("settings") != settings:
                raise StudyError(
                    f"{path}: made with other settings "
                    f"({differences(old.get('settings', {}), settings)}); "
                    "resume with the same ones, or --restart"
                )
            if end != path.stat().st_size:
                with open(path, "r+b") as fh:
                    fh.truncate(end)
            return records
    with open(path, "w", encoding="utf-8") as fh:
        append_record(fh, header)
    return []


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def short(exc: BaseException, limit: int = 160) -> str:
    text = one_line(exc)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Engine:
    """A study's Dask client as a context manager: ``client`` when given (left open),
    else the scheduler at ``scheduler`` or ``$DASK_SCHEDULER_ADDRESS`` (connected on
    entry, so an unreachable one fails before any work), else a local cluster of
    ``workers`` started with ``environ`` (see :func:`connect`) on the first :meth:`get`:
    a resumed study with nothing left to do starts none."""

    def __init__(self, client=None, scheduler: str | None = None, workers: int | None = None,
                 environ: dict | None = None) -> None:  # fmt: skip
        self.client, self.workers, self.environ = client, workers, environ
        self.address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS") or None
        self.own = client is None
        self.cluster = None

    def __enter__(self) -> Engine:
        if self.own and self.address:
            self.client, self.cluster = connect(self.address)
        return self

    def get(self):
        """The client, a local cluster's started now where there is none yet."""
        if self.client is None:
            self.client, self.cluster = connect(None, self.workers, self.environ)
        return self.client

    def __exit__(self, *exc) -> None:
        if self.own and self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def probe(address: str) -> None:
    """Fail fast (one line) on an address that is malformed, where nothing listens or
    where what answers is no Dask scheduler: a handshake of Dask's own transport, without
    a client (a client whose start failed spends another 10 s closing)."""
    import asyncio

    from distributed.comm import connect as comm_connect
    from distributed.comm.addressing import parse_address
    from distributed.comm.registry import backends

    try:
        scheme, _ = parse_address(address)
    except (ValueError, TypeError) as exc:
        raise StudyError(f"scheduler {address!r}: {' '.join(str(exc).split())}") from None
    if scheme not in backends:
        raise StudyError(
            f"scheduler {address!r}: unknown scheme {scheme!r} (expected one of "
            f"{', '.join(sorted(backends))})"
        )

    async def handshake() -> None:
        comm = await comm_connect(address, timeout=CONNECT_TIMEOUT)
        await comm.close()

    try:
        asyncio.run(asyncio.wait_for(handshake(), CONNECT_TIMEOUT + 1))
    except ValueError as exc:  # a malformed address
        raise StudyError(f"scheduler {address!r}: {' '.join(str(exc).split())}") from None
    except Exception as exc:  # noqa: BLE001 — refused, timed out, garbage: all unreachable
        if isinstance(exc, OSError) and exc.strerror:
            reason = exc.strerror
        elif isinstance(exc, TimeoutError | asyncio.TimeoutError):
            reason = "timed out"
        else:
            reason = short(exc)
        raise StudyError(
            f"scheduler {address}: unreachable within {CONNECT_TIMEOUT:g} s ({reason})"
        ) from None


#: A local cluster's settings: its servers' own periodic work (the workers' statistical
#: profiler every 10 ms, event-loop health ticks every 20 ms, system and memory monitors)
#: shares the cores with the walks; sampled less often it costs them less.
QUIET_CLUSTER = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "1s",
}


#: What Dask sets in a local worker's environment before it starts, without its
#: ``OMP/MKL/OPENBLAS_NUM_THREADS=1``: a design run under ``OPENBLAS_NUM_THREADS=1`` takes
#: other iterates than the same design in a plain process (measured: the humanoid's
#: observer, 7 BMI iterations instead of 8), so tasks that design limit BLAS to one thread
#: with threadpoolctl instead, as the main job does.
DESIGN_WORKER_ENVIRON = {"MALLOC_TRIM_THRESHOLD_": 65536}


def connect(scheduler: str | None = None, workers: int | None = None, environ: dict | None = None):
    """(client, cluster): a client of the scheduler at ``scheduler`` (or
    ``$DASK_SCHEDULER_ADDRESS``; cluster None), else of a new ``LocalCluster`` of
    ``workers`` single-threaded worker processes (default: one per core), started with
    ``environ`` where given instead of Dask's ``distributed.nanny.pre-spawn-environ``."""
    import dask
    from dask.distributed import Client, LocalCluster

    address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS") or None
    if address:
        probe(address)
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
        except Exception as exc:  # noqa: BLE001 — whatever answered, it is no scheduler
            raise StudyError(
                f"scheduler {address}: cannot connect within {CONNECT_TIMEOUT:g} s ({short(exc)})"
            ) from None
        try:
            client.wait_for_workers(1, timeout=WORKER_TIMEOUT)
        except (TimeoutError, OSError):
            client.close()
            raise StudyError(
                f"scheduler {address}: no worker joined within {WORKER_TIMEOUT:g} s"
            ) from None
        return client, None
    config = dict(QUIET_CLUSTER)
    if environ is not None:
        config["distributed.nanny.pre-spawn-environ"] = environ
    with dask.config.set(config):
        cluster = LocalCluster(
            n_workers=workers or default_workers(),
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # a free port: 8787 clashes with a second study
        )
    return Client(cluster, set_as_default=False), cluster
