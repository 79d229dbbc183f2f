"""The memory budget of ``POST /v1/refine`` jobs: each job is priced before it starts, and runs only when its
price fits in what the server's running jobs leave of ``refine_memory_bytes``.

A job's price is what its frames and rows will take, not what its upload weighs: a 2.6 MB zstd Parquet file
expands to a 36,000-frame job (issue 22: three such jobs at once took the server to 2.6-2.8 GiB). :func:`job_cost`
reads the count of rows (Parquet: the file's footer; CSV: its line breaks) or of objects (JSON) from the spooled
upload, without parsing it, and prices

* the process that runs the job (a refine child: interpreter, engine, pandas and Arrow),
* the reader's peak per table row (Arrow's buffers and the DataFrame, the largest part of a job's memory), or the
  JSON parser's estimated peak (:func:`physiopose.service.uploads.json_parse_estimate`),
* the dense per-frame arrays (input landmarks; the refinement and its response are produced a chunk of frames at a
  time, :mod:`physiopose.service.job`, so the outputs are no per-frame term), for at most
  ``min(rows, max_refine_frames)`` frames: every frame needs a row, and more frames are refused by the reader.

The running jobs' prices are kept in a :class:`Ledger`: :class:`LocalLedger` within one process, or
:class:`FileLedger` (a small JSON file under ``flock``) shared by the worker processes of one ``physiopose serve``
(which sets ``PHYSIOPOSE_REFINE_LEDGER``), since the workers' refine children share the host's memory. Entries of
processes that are gone (a worker killed mid-job) do not count.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

MiB = 1024 * 1024

# Measured (2026-12-22, Python 3.11, this branch; peak resident memory of ``python -m physiopose.service.job`` on
# benchmarks/abuse_service.py's tiled recordings, sampled every 10 ms): 3,000 frames of Parquet (198,000 rows)
# 350 MiB (PSS 286), 36,000 frames (2,376,000 rows) 728 MiB (PSS 687): 310 MiB of base and ~180 B per row.
CHILD_BASE_BYTES = 320 * MiB
"""A refine child's own memory: the interpreter with NumPy, numba's engine, the prior, pandas and Arrow."""
READ_BYTES_PER_ROW = 180
"""The reader's peak per landmark-table row (Arrow's buffers, then the DataFrame and its columns as arrays)."""
BYTES_PER_FRAME = 2 * 1024
"""The dense arrays of one frame of input (normalized, world, visibility: 33 × 7 float64 = 1,848 B), for the
frames a file may hold however few rows each has; the chunk being refined and encoded is a few MB."""


@dataclass(frozen=True)
class JobCost:
    """What a job is priced at, and from what."""

    frames: int
    """Upper bound of the job's frames (``min(rows, max_refine_frames)``)."""
    read_bytes: int
    """The reader's peak (tables: rows × :data:`READ_BYTES_PER_ROW`; JSON: the parse estimate)."""

    @property
    def bytes(self) -> int:
        return CHILD_BASE_BYTES + self.read_bytes + self.frames * BYTES_PER_FRAME


def count_lines(path: Path, block: int = 1 << 20) -> int:
    """Line breaks in a file (a CSV table's rows, plus its header), read a block at a time."""
    n, last = 0, b"\n"
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            n += chunk.count(b"\n")
            last = chunk[-1:]
    return n + (last != b"\n")  # a last line without its line break counts too


def count_objects(path: Path, block: int = 1 << 20) -> int:
    """Opening braces in a file: every frame of landmark JSON is an object, so an upper bound of its frames."""
    n = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            n += chunk.count(b"{")
    return n


def parquet_rows(path: Path) -> int:
    """Rows of a Parquet file, from its footer (no data page is read). ValueError if it is no Parquet file."""
    import pyarrow.parquet as pq

    try:
        return int(pq.read_metadata(path).num_rows)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise ValueError(f"no readable parquet footer ({str(exc).replace(str(path), 'upload')})") from None


def job_cost(path: Path, suffix: str, max_frames: int, json_estimate: int | None = None) -> JobCost:
    """The price of refining the spooled upload ``path`` (``suffix`` .json/.parquet/.csv), read without parsing it."""
    if suffix == ".json":
        estimate = json_estimate if json_estimate is not None else path.stat().st_size * 20
        return JobCost(min(max_frames, count_objects(path)), estimate)
    rows = parquet_rows(path) if suffix in (".parquet", ".pq") else max(0, count_lines(path) - 1)
    return JobCost(min(max_frames, rows), rows * READ_BYTES_PER_ROW)


class Ledger(Protocol):
    """The prices of the jobs running now (bytes by job id)."""

    def try_reserve(self, job_id: str, nbytes: int, budget: int) -> bool:
        """Add the job if the running jobs' prices and ``nbytes`` together fit in ``budget``; True if added."""
        ...

    def release(self, job_id: str) -> None:
        """Remove the job (finished, failed or cancelled); a job not there is ignored."""
        ...

    def reserved(self) -> int:
        """The running jobs' prices together."""
        ...


def _fits(running: int, nbytes: int, budget: int) -> bool:
    return running + nbytes <= budget  # a price above the whole budget is refused before it waits (413)


class LocalLedger:
    """The running jobs of this process (``create_app`` without a shared ledger; one worker)."""

    def __init__(self) -> None:
        self._jobs: dict[str, int] = {}
        self._lock = threading.Lock()

    def try_reserve(self, job_id: str, nbytes: int, budget: int) -> bool:
        with self._lock:
            if not _fits(sum(self._jobs.values()), nbytes, budget):
                return False
            self._jobs[job_id] = nbytes
            return True

    def release(self, job_id: str) -> None:
        with self._lock:
            self._jobs.pop(job_id, None)

    def reserved(self) -> int:
        with self._lock:
            return sum(self._jobs.values())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FileLedger:
    """The running jobs of every worker process of one server, in a JSON file ``{job id: [pid, bytes]}`` that each
    change reads and rewrites under an exclusive ``flock`` (a few hundred bytes: one entry per running job)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    @contextlib.contextmanager
    def _locked(self):  # type: ignore[no-untyped-def]
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            with os.fdopen(os.dup(fd), "r+", encoding="utf-8") as fh:
                try:
                    raw = json.loads(fh.read() or "{}")
                except ValueError:  # a torn or foreign file: start afresh (the running jobs re-register nothing,
                    raw = {}  # so the budget is briefly optimistic, never stuck)
                jobs = {
                    str(k): (int(v[0]), int(v[1]))
                    for k, v in (raw.items() if isinstance(raw, dict) else ())
                    if isinstance(v, list) and len(v) == 2 and _alive(int(v[0]))
                }
                yield jobs
                fh.seek(0)
                fh.truncate()
                fh.write(json.dumps({k: list(v) for k, v in jobs.items()}))
        finally:
            os.close(fd)  # releases the lock

    def try_reserve(self, job_id: str, nbytes: int, budget: int) -> bool:
        with self._locked() as jobs:
            if not _fits(sum(b for _, b in jobs.values()), nbytes, budget):
                return False
            jobs[job_id] = (os.getpid(), nbytes)
            return True

    def release(self, job_id: str) -> None:
        with self._locked() as jobs:
            jobs.pop(job_id, None)

    def reserved(self) -> int:
        with self._locked() as jobs:
            return sum(b for _, b in jobs.values())


def make_ledger(path: str) -> Ledger:
    """:class:`FileLedger` at ``path``, or a :class:`LocalLedger` for ``""``."""
    return FileLedger(path) if path else LocalLedger()
