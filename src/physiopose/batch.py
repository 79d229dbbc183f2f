"""``physiopose batch INPUTS… -o OUT``: many recordings at once on a Dask cluster (added to the main CLI by
:func:`register`).

Each input (a video, or a landmark file) gets the same output folder as ``physiopose run`` / ``physiopose refine``
would write, under ``OUT`` (:func:`output_names`); the work of one input is exactly those commands' code path
(:func:`process_input` calls :func:`physiopose.runner.run_video` / :func:`physiopose.runner.refine_file` with the
:class:`physiopose.runner.RunOptions` of :meth:`BatchOptions.run_options`), run as one Dask task on one worker. A
failed input is a row of the summary with its error, never the end of the batch. Inputs whose folder is already a
finished run (:func:`physiopose.runner.completed_run_summary`) are skipped, so a batch that was interrupted or had
failures is simply run again. With ``--all-people`` each input's folder holds a folder per person, as
``run --all-people`` writes it.

Nothing heavy is imported at module level: the main CLI imports this module for every command; dask is imported
only when a batch starts (``pip install "physiopose[batch]"``).
"""

from __future__ import annotations

import contextlib
import csv
import glob
import html
import io
import json
import logging
import os
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv")
"""Files a folder or a pattern contributes as videos (``run``). A file named explicitly is a video unless it has
a landmark suffix, whatever its suffix (``run`` refuses what is not a video)."""
LANDMARK_SUFFIXES = (".parquet", ".pq", ".csv", ".json")
"""Files taken as landmark files (``refine``); ``*.meta.json`` (a CSV's metadata) never."""

SUMMARY_CSV = "batch.csv"
SUMMARY_HTML = "batch.html"
LOG_FILE = "batch.log"

DEFAULT_CONNECT_TIMEOUT_S = 10.0

COLUMNS = (
    "input",
    "kind",
    "status",
    "error",
    "output",
    "frames",
    "frames_with_person",
    "people",
    "duration_s",
    "bone_length_variance_before_mm2",
    "bone_length_variance_after_mm2",
    "wall_s",
    "worker",
    "notes",
)
"""Columns of ``OUT/batch.csv`` (docs/FILES.md §9)."""


# ---------------------------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BatchInput:
    """One input of a batch: its absolute path, ``video`` or ``landmarks``, and its output folder's name."""

    path: str
    kind: str
    name: str


def input_kind(path: str | Path) -> str:
    """``landmarks`` for a landmark file (by suffix), else ``video``."""
    return "landmarks" if Path(path).suffix.lower() in LANDMARK_SUFFIXES else "video"


def _is_input_file(path: Path) -> bool:
    name = path.name.lower()
    if name.startswith(".") or name.endswith(".meta.json"):
        return False
    return path.suffix.lower() in VIDEO_SUFFIXES + LANDMARK_SUFFIXES


def folder_inputs(folder: Path, skip: Sequence[Path] = ()) -> list[Path]:
    """The videos and landmark files under ``folder`` (recursively, sorted). Not searched: hidden folders, the
    folders in ``skip`` (the batch's own output folder), and physiopose run folders (they hold a
    ``summary.json``: their landmarks.csv is an output, not an input)."""
    from physiopose.runner import COMPLETE_MARKER

    skipped = {p.resolve() for p in skip}
    found: list[Path] = []
    for root, dirs, files in os.walk(folder):
        here = Path(root)
        if COMPLETE_MARKER in files and here != folder:
            dirs[:] = []
            continue
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and (here / d).resolve() not in skipped)
        found += [here / f for f in sorted(files) if _is_input_file(here / f)]
    return found


def expand_inputs(specs: Sequence[str | Path], skip: Sequence[Path] = ()) -> list[Path]:
    """Files, folders (:func:`folder_inputs`) and glob patterns (``**`` for any depth; only video and landmark
    files are taken from a pattern) → the list of input files, each once, in the order given.

    Raises:
        FileNotFoundError: a path that does not exist (and is no pattern).
        ValueError: a folder without any input, a pattern that matches none.
    """
    found: list[Path] = []
    for spec in specs:
        p = Path(spec).expanduser()
        if p.is_dir():
            hits = folder_inputs(p, skip)
            if not hits:
                raise ValueError(f"{spec}: no video or landmark file in this folder")
        elif p.exists():
            hits = [p]
        elif any(c in str(spec) for c in "*?["):
            hits = []
            for m in sorted(glob.glob(str(p), recursive=True)):
                mp = Path(m)
                hits += folder_inputs(mp, skip) if mp.is_dir() else [mp] if _is_input_file(mp) else []
            if not hits:
                raise ValueError(f"{spec}: no video or landmark file matches this pattern")
        else:
            raise FileNotFoundError(f"input not found: {spec}")
        found += hits
    seen: set[Path] = set()
    unique = []
    for f in found:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique


def output_names(paths: Sequence[Path]) -> list[str]:
    """Output folder names, unique within the batch (docs/CLI.md, ``physiopose batch``):

    * ``<stem>`` (the file name without its extension) when no other input has that stem;
    * inputs with the same stem in different folders: ``<stem>@<folders>``, with as many of the nearest parent
      folder names (joined by ``+``) as it takes to tell them apart (``a/x/clip.mp4``, ``b/x/clip.mp4`` →
      ``clip@a+x``, ``clip@b+x``);
    * inputs in one folder that differ only by extension also get ``_<extension>`` (``clip.mp4``, ``clip.csv`` →
      ``clip_mp4``, ``clip_csv``);
    * anything still equal (case-insensitive) gets ``~2``, ``~3``….

    The names depend on the batch's inputs only (the same INPUTS give the same names on a re-run)."""
    abs_paths = [Path(os.path.abspath(p)) for p in paths]
    stems = [(p.stem.lstrip(".") or "input") for p in abs_paths]
    names = list(stems)
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(stems):
        groups.setdefault(s.lower(), []).append(i)
    for idx in groups.values():
        if len(idx) < 2:
            continue
        parents = [abs_paths[i].parent.parts[1:][::-1] for i in idx]  # nearest first, without the root
        distinct = {abs_paths[i].parent for i in idx}
        k = 0
        if len(distinct) > 1:
            depth = max(len(p) for p in parents)
            k = next(
                (n for n in range(1, depth + 1) if len({tuple(p[:n]) for p in parents}) == len(distinct)),
                depth,
            )
        for j, i in enumerate(idx):
            tail = "+".join(reversed(parents[j][:k]))
            names[i] = stems[i] + (f"@{tail}" if tail else "")
        by_name: dict[str, list[int]] = {}
        for i in idx:
            by_name.setdefault(names[i].lower(), []).append(i)
        for same in by_name.values():
            if len(same) > 1:
                for i in same:
                    names[i] += "_" + (abs_paths[i].suffix.lstrip(".").lower() or "noext")
    taken: dict[str, int] = {}
    for i, n in enumerate(names):
        count = taken.get(n.lower(), 0) + 1
        taken[n.lower()] = count
        if count > 1:
            names[i] = f"{n}~{count}"
    return names


def batch_inputs(specs: Sequence[str | Path], outdir: Path) -> list[BatchInput]:
    """:func:`expand_inputs` (``outdir`` not searched) with kinds and output folder names."""
    paths = expand_inputs(specs, skip=[outdir])
    return [BatchInput(os.path.abspath(p), input_kind(p), n) for p, n in zip(paths, output_names(paths), strict=True)]


# ---------------------------------------------------------------------------------------------------------------
# one input, on a worker
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BatchOptions:
    """The options of ``run``/``refine`` that apply to every input of a batch (named as the flags; each input
    gets those of its command, :meth:`run_options`: ``model``, ``max_frames``, ``no_overlay``, ``no_people_scan``,
    ``rotate`` are for videos only)."""

    intrinsics: str | None = None
    camera_name: str | None = None
    hfov: float | None = None
    model: str | None = None
    max_frames: int | None = None
    person: str | None = None
    frames: str | None = None
    no_overlay: bool = False
    no_report: bool = False
    no_people_scan: bool = False
    rotate: int = 0
    overwrite: bool = False
    prior: str = "default"
    all_people: bool = False

    def run_options(self, item: BatchInput, folder: str | Path) -> Any:
        """The :class:`physiopose.runner.RunOptions` of one input written into ``folder``: a video's (``run``)
        or a landmark file's (``refine``). Raises ValueError as the commands refuse their options."""
        from physiopose.runner import RunOptions

        common: dict[str, Any] = dict(
            outdir=Path(folder),
            intrinsics=None if self.intrinsics is None else Path(self.intrinsics),
            camera_name=self.camera_name,
            hfov=self.hfov,
            person=self.person,
            frames=self.frames,
            report=not self.no_report,
            overwrite=self.overwrite,
            prior=self.prior,
            all_people=self.all_people,
        )
        if item.kind != "video":
            return RunOptions(landmarks=Path(item.path), **common)
        return RunOptions(
            video=Path(item.path),
            model=self.model,
            max_frames=self.max_frames,
            overlay=not self.no_overlay,
            people_scan=not self.no_people_scan,
            rotate=self.rotate,
            **common,
        )

    def check(self) -> None:
        """Refuse what every input would refuse, before any worker starts: the options of a video's and of a
        landmark file's run (:class:`physiopose.runner.RunOptions`), and the prior file (loaded once here)."""
        from physiopose.runner import prior_config

        for kind in ("video", "landmarks"):
            self.run_options(BatchInput(path="input", kind=kind, name="input"), "output")
        prior_config(self.prior)


def one_line(exc: BaseException) -> str:
    """An exception as one line (the way the CLI reports it)."""
    msg = str(exc) or type(exc).__name__
    filename = getattr(exc, "filename", None)
    if isinstance(exc, OSError) and filename and str(filename) not in msg:
        msg = f"{msg}: {filename}"
    return " ".join(msg.split())


def summary_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The batch table's figures from a run's ``summary.json``. ``people``: the people the multi-person scan saw
    in view (videos), else the people seen in turn (tracked-person changes; 1 for one person). An ``--all-people``
    run's top-level summary gives the input's frames and the people refined (each one's figures are in its own
    ``person-<id>/summary.json``)."""
    people = summary.get("people") or {}
    if people.get("all_people"):
        return {"frames": (summary.get("input") or {}).get("frames"), "people": len(people.get("runs") or [])}
    s = summary.get("summary", {})
    variance = s.get("bone_length_variance_mm2", {})
    in_view = people.get("in_view") or {}
    tracks = in_view.get("tracks") or []
    segments = people.get("segments") or []
    return {
        "frames": s.get("frames"),
        "frames_with_person": s.get("frames_with_person"),
        "people": len(tracks) if tracks else len(segments),
        "duration_s": s.get("duration_s"),
        "bone_length_variance_before_mm2": (variance.get("blazepose") or {}).get("mean"),
        "bone_length_variance_after_mm2": (variance.get("refined") or {}).get("mean"),
    }


def _notes(text: str) -> str:
    """The command's ``physiopose: note/warning`` lines, joined by `` | ``."""
    keep = [" ".join(line.split()) for line in text.splitlines() if line.startswith("physiopose: ")]
    return " | ".join(keep)


def _worker_events(topic: str | None, item: BatchInput) -> Callable[[str, int, int | None], None] | None:
    """A progress listener (:data:`physiopose.runner.PROGRESS_LISTENER`) that sends Dask events on ``topic`` from
    this worker to the batch's client; None outside a worker or without a topic."""
    if topic is None:
        return None
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None

    def tell(what: str, done: int, total: int | None) -> None:
        worker.log_event(topic, {"input": item.path, "what": what, "done": done, "total": total})

    return tell


def process_input(
    item: BatchInput, folder: str, options: BatchOptions, expected_version: str, events: str | None = None
) -> dict[str, Any]:
    """Run one input on this process, exactly as ``physiopose run`` (a video) or ``physiopose refine`` (a
    landmark file) would with ``-o folder -q``, and return its row of the batch table. Every error is caught and
    returned in the row (``status`` failed, ``error`` one line, ``traceback``); the command's printed lines are
    kept (``notes``, ``log``). Progress bars stay off (stderr is captured, not a terminal); with ``events`` (a Dask
    topic) the progress goes to the client as events instead (:func:`_worker_events`)."""
    import numpy as np

    import physiopose
    from physiopose import runner

    tell = _worker_events(events, item)
    token = runner.PROGRESS_LISTENER.set(tell)

    t0 = time.perf_counter()
    row: dict[str, Any] = {"input": item.path, "kind": item.kind, "output": folder, "status": "done", "error": ""}
    row["worker"] = f"{os.uname().nodename}:{os.getpid()}"
    buf = io.StringIO()
    log = runner.RunLog(lambda kind, line: buf.write(f"physiopose: {kind}: {line}\n"))
    try:
        if physiopose.__version__ != expected_version:
            raise RuntimeError(
                f"this worker runs physiopose {physiopose.__version__}, the batch was started with "
                f"{expected_version}: install the same version on every worker"
            )
        run_options = options.run_options(item, folder)
        entry = runner.run_video if item.kind == "video" else runner.refine_file
        with (
            contextlib.redirect_stdout(buf),
            contextlib.redirect_stderr(buf),
            np.errstate(divide="ignore", invalid="ignore", over="ignore"),
            warnings.catch_warnings(),
        ):
            warnings.simplefilter("ignore", RuntimeWarning)  # degenerate input: the error message says it
            outcome = entry(run_options, log)
        buf.write(f"outputs in {outcome.outdir}/: " + ", ".join(outcome.summary["outputs"]["files"]) + "\n")
        summary = json.loads((Path(folder) / "summary.json").read_text(encoding="utf-8"))
        row.update(summary_figures(summary))
    except Exception as exc:  # one input's failure is a row of the table, never the end of the batch
        row.update(status="failed", error=one_line(exc), output="", traceback=traceback.format_exc())
    finally:
        runner.PROGRESS_LISTENER.reset(token)
    row["wall_s"] = time.perf_counter() - t0
    row["notes"] = _notes(buf.getvalue())
    row["log"] = buf.getvalue()
    return row


# ---------------------------------------------------------------------------------------------------------------
# the cluster
# ---------------------------------------------------------------------------------------------------------------
def import_dask() -> Any:
    """``dask.distributed``, or an ImportError that says how to install it."""
    try:
        import dask.distributed
    except ImportError as exc:
        raise ImportError(f'physiopose batch needs dask.distributed ({exc}): pip install "physiopose[batch]"') from None
    return dask.distributed


def default_workers() -> int:
    """One local worker per CPU core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def _quiet_distributed() -> Iterator[None]:
    """distributed's own log lines (connection retries, shutdown) off the console."""
    logger = logging.getLogger("distributed")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


@contextlib.contextmanager
def dask_client(
    workers: int | None = None, scheduler: str | None = None, timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S
) -> Iterator[Any]:
    """A Dask client: on an existing cluster (``scheduler`` address, its workers checked by
    :func:`check_workers`), else on a new local cluster of ``workers`` processes with one thread each (closed at
    the end).

    Raises:
        ImportError: dask.distributed missing.
        RuntimeError: the scheduler cannot be reached, has no worker, or a worker lacks this physiopose.
    """
    dd = import_dask()
    if scheduler is not None:
        if workers is not None:
            raise ValueError("--workers is for the local cluster: with --scheduler the cluster's workers are used")
        with _quiet_distributed():
            try:
                check_address(scheduler)
                client = dd.Client(scheduler, timeout=timeout_s, set_as_default=False)
            except (OSError, TimeoutError, ValueError, TypeError) as exc:
                raise RuntimeError(
                    f"cannot connect to the Dask scheduler at {scheduler!r} ({one_line(exc)}); is a scheduler "
                    "running there (`dask scheduler`), and is the address right (e.g. tcp://host:8786)?"
                ) from None
        try:
            check_workers(client, scheduler, timeout_s)
            yield client
        finally:
            with _quiet_distributed():
                client.close()
        return
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise ValueError(f"--workers must be at least 1, got {n}")
    with _quiet_distributed():
        cluster = dd.LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",  # the scheduler's HTTP routes on a free loopback port, not 8787
            scheduler_kwargs={"dashboard": False},
            silence_logs=logging.ERROR,
        )
        client = dd.Client(cluster, set_as_default=False)
    try:
        yield client
    finally:
        with _quiet_distributed():
            client.close()
            cluster.close()


def check_address(address: str) -> None:
    """Refuse a scheduler address that is no address (ValueError) before a client is made of it (a client
    made of a bad address is left half-open, and waits 20 s at exit to close)."""
    from distributed.comm.addressing import get_address_host_port, normalize_address

    host, port = get_address_host_port(normalize_address(address))
    if not host or not 0 < int(port) < 65536:
        raise ValueError(f"no host or a port outside 1-65535 in {address!r}")


def check_workers(client: Any, where: str, timeout_s: float) -> int:
    """The cluster has a worker, and each has this version of physiopose installed; returns the worker count.

    Raises:
        RuntimeError: no worker within ``timeout_s``, or a worker without physiopose or with another version.
    """
    from importlib.metadata import version

    import physiopose

    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (TimeoutError, OSError) as exc:
        raise RuntimeError(f"the Dask scheduler at {where} has no worker ({one_line(exc)})") from None
    found = client.run(version, "physiopose", on_error="return")  # stdlib function: no physiopose needed to run it
    bad = []
    for addr, v in sorted(found.items()):
        if isinstance(v, BaseException):
            bad.append(f"{addr}: physiopose not installed")
        elif v != physiopose.__version__:
            bad.append(f"{addr}: physiopose {v}")
    if bad:
        raise RuntimeError(
            f"the workers of the Dask cluster at {where} need physiopose {physiopose.__version__} installed (the "
            f"version this command runs): {'; '.join(bad)}"
        )
    return len(found)


# ---------------------------------------------------------------------------------------------------------------
# the batch
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """Rows of the batch table (in input order), and what ran."""

    rows: list[dict[str, Any]]
    outdir: Path
    wall_s: float
    workers: int
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "failed"]


def _skipped_row(item: BatchInput, folder: Path, summary: dict[str, Any]) -> dict[str, Any]:
    row = {"input": item.path, "kind": item.kind, "status": "skipped", "error": "", "output": str(folder)}
    row.update(summary_figures(summary))
    row["notes"] = "finished earlier (this folder is a complete run; --overwrite to redo it)"
    return row


def _lost_row(item: BatchInput, exc: BaseException, tb: str) -> dict[str, Any]:
    """The row of a task that returned no row (its worker died: KilledWorker; cancelled)."""
    err = f"{type(exc).__name__}: {one_line(exc)}"
    return {"input": item.path, "kind": item.kind, "status": "failed", "error": err, "output": "", "traceback": tb}


class _Log:
    """OUT/batch.log: a header per batch, then each failed input's traceback and each input's printed lines."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, text: str) -> None:
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(text if text.endswith("\n") else text + "\n")

    def row(self, row: dict[str, Any]) -> None:
        parts = [f"--- {row['status']}: {row['input']} -> {row['output']}"]
        if row.get("error"):
            parts.append(f"error: {row['error']}")
        if row.get("log", "").strip():
            parts.append(row["log"].rstrip())
        if row.get("traceback"):
            parts.append(row["traceback"].rstrip())
        self.write("\n".join(parts))


@contextlib.contextmanager
def _progress(total: int, done: int, enabled: bool | None) -> Iterator[Any]:
    """A rich progress bar over the inputs on stderr (when it is a terminal); yields ``(advance, echo)``."""
    from physiopose import runner

    if enabled is None:
        enabled = runner.progress_enabled()
    if not enabled:
        yield (lambda: None), (lambda line: typer.echo(line, err=True))
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]batch"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("inputs"),
        TimeElapsedColumn(),
        console=Console(file=runner.console_stderr()),
    )
    with progress:
        task = progress.add_task("batch", total=total, completed=done)

        def echo(line: str) -> None:
            progress.console.print(line, markup=False, highlight=False, soft_wrap=True)

        yield (lambda: progress.advance(task)), echo


def run_batch(
    inputs: Sequence[str | Path],
    outdir: str | Path,
    *,
    options: BatchOptions | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
    progress: bool | None = None,
) -> BatchResult:
    """Every input on the Dask cluster, its output folder under ``outdir``; skips the finished ones (unless
    ``options.overwrite``); prints one line per failed input; writes ``batch.csv``, ``batch.html`` and appends
    to ``batch.log`` in ``outdir``. A failed input does not stop the others (see :attr:`BatchResult.failed`).

    Raises (before any input runs): FileNotFoundError / ValueError for bad INPUTS or OUT, ImportError without
    dask, RuntimeError when the cluster cannot be used.
    """
    import physiopose
    from physiopose import runner

    options = options or BatchOptions()
    t0 = time.perf_counter()
    out = Path(os.path.abspath(Path(outdir).expanduser()))
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} is an existing file, not a folder")
    items = batch_inputs(inputs, out)
    if options.intrinsics is not None and not Path(options.intrinsics).is_file():
        raise FileNotFoundError(f"intrinsics file not found: {options.intrinsics}")
    out.mkdir(parents=True, exist_ok=True)
    log = _Log(out / LOG_FILE)
    log.write(
        f"=== physiopose {physiopose.__version__} batch {time.strftime('%Y-%m-%dT%H:%M:%S%z')}: {len(items)} "
        f"inputs, {'scheduler ' + scheduler if scheduler else 'local cluster'}"
    )
    rows: dict[str, dict[str, Any]] = {}
    todo: list[BatchInput] = []
    for item in items:
        summary = None if options.overwrite else runner.completed_run_summary(out / item.name)
        if summary is not None:
            rows[item.name] = _skipped_row(item, out / item.name, summary)
        else:
            todo.append(item)
    n_workers = 0
    if todo:
        with dask_client(workers, scheduler, timeout_s) as client:
            n_workers = len(client.nthreads())
            typer.echo(
                f"physiopose: batch of {len(items)} inputs: {len(rows)} finished earlier, {len(todo)} to run on "
                f"{n_workers} worker{'s' if n_workers != 1 else ''} (a line as each one finishes)",
                err=True,
            )
            rows.update(_run_on_cluster(client, todo, out, options, log, progress, done=len(rows)))
    ordered = [rows[item.name] for item in items]
    write_summary_csv(out / SUMMARY_CSV, ordered)
    write_summary_html(out / SUMMARY_HTML, ordered, title=f"physiopose batch — {out.name}")
    counts = {s: sum(r["status"] == s for r in ordered) for s in ("done", "skipped", "failed")}
    wall = time.perf_counter() - t0
    log.write(f"=== end: {counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed, {wall:.1f} s")
    return BatchResult(ordered, out, wall, n_workers, counts)


def _run_on_cluster(
    client: Any,
    todo: list[BatchInput],
    out: Path,
    options: BatchOptions,
    log: _Log,
    progress: bool | None,
    done: int,
) -> dict[str, dict[str, Any]]:
    """Submit one task per input, collect the rows as they finish (progress, one line per failure, the log)."""
    import physiopose

    dd = import_dask()
    token = uuid.uuid4().hex[:8]
    topic = f"physiopose-batch-{token}"
    futures = {
        client.submit(
            process_input,
            item,
            str(out / item.name),
            options,
            physiopose.__version__,
            topic,
            key=f"physiopose-batch-{token}-{i}",
            pure=False,
            retries=0,
        ): item
        for i, item in enumerate(todo)
    }
    rows: dict[str, dict[str, Any]] = {}
    with _progress(done + len(todo), done, progress) as (advance, echo):

        def on_event(event: Any) -> None:  # the workers' progress (process_input's events), on the client's loop
            with contextlib.suppress(Exception):
                echo(progress_line(event[1]))

        client.subscribe_topic(topic, on_event)
        for fut in dd.as_completed(list(futures), loop=client.loop):
            item = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # the task returned nothing: its worker died or it was cancelled
                tb = "".join(traceback.format_tb(fut.traceback())) if fut.status == "error" else ""
                row = _lost_row(item, exc, tb)
            log.row(row)
            for line in input_lines(item, row, done=done + len(rows) + 1, total=done + len(todo)):
                echo(line)
            rows[item.name] = row
            advance()
        with contextlib.suppress(Exception):
            client.unsubscribe_topic(topic)
    return rows


def progress_line(event: dict[str, Any]) -> str:
    """A worker's progress event as one line: ``physiopose: clip.mp4: BlazePose 60/120 frames``."""
    name = Path(str(event.get("input", "?"))).name
    done, total = event.get("done", 0), event.get("total")
    return f"physiopose: {name}: {event.get('what', '?')} {done}" + (f"/{total}" if total else "") + " frames"


def _with_path(path: str, message: str) -> str:
    """``path: message``, unless the message names the input already (most of the commands' errors do)."""
    return message if path in message or Path(path).name in message else f"{path}: {message}"


def input_lines(item: BatchInput, row: dict[str, Any], *, done: int, total: int) -> list[str]:
    """What the batch prints when an input finishes: a progress line (``done``/``total``, what it wrote, its wall
    time), then the warnings its command printed (several people in view, a change of person, a truncated video:
    ``run`` prints them, the batch shows them too, not only in its table), or its error — the input's path said
    once."""
    name = Path(item.path).name
    wall = row.get("wall_s")
    took = "" if wall is None else f", {wall:.1f} s"
    if row["status"] == "failed":
        return [
            f"physiopose: [{done}/{total}] {name}: failed{took}",
            f"physiopose: error: {_with_path(item.path, row['error'])}",
        ]
    frames = row.get("frames")
    if frames is None:
        what = ""
    elif row.get("frames_with_person") is None:  # --all-people: each person in a folder of their own
        what = f" ({frames} frames, {row.get('people')} people, each in OUT/{Path(row['output']).name}/person-<id>/)"
    else:
        what = f" ({frames} frames, {row.get('frames_with_person')} with a person)"
    lines = [f"physiopose: [{done}/{total}] {name}: done{took} -> {row['output']}{what}"]
    for ln in (row.get("log") or "").splitlines():
        if ln.startswith("physiopose: warning: "):
            lines.append("physiopose: warning: " + _with_path(item.path, ln.removeprefix("physiopose: warning: ")))
    return lines


# ---------------------------------------------------------------------------------------------------------------
# the summary table
# ---------------------------------------------------------------------------------------------------------------
def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def write_text_atomic(path: Path, text: str) -> None:
    """:func:`physiopose.io.write_text_atomic`: written beside, then moved into place (a reader never sees half a
    table; the file is readable by others, as every output of a run)."""
    from physiopose.io import write_text_atomic as write

    write(path, text)


def write_summary_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """``batch.csv``: one row per input, the :data:`COLUMNS` (written beside, then moved into place)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in COLUMNS])
    write_text_atomic(path, buf.getvalue())


def _html_row(r: dict[str, Any], base: Path) -> str:
    out = Path(r["output"])
    try:
        rel = out.relative_to(base).as_posix()
    except ValueError:
        rel = out.as_posix()
    link = f"{rel}/report.html" if (out / "report.html").is_file() else f"{rel}/"
    people = sorted(out.glob("person-*/report.html")) if not (out / "report.html").is_file() else []
    before, after = r.get("bone_length_variance_before_mm2"), r.get("bone_length_variance_after_mm2")
    variance = "" if before is None or after is None else f"{before:.0f} → {after:.0f}"
    duration = "" if r.get("duration_s") is None else f"{r['duration_s']:.2f}"
    cells = [
        html.escape(r["input"]),
        html.escape(r["kind"]),
        f'<span class="{html.escape(r["status"])}">{html.escape(r["status"])}</span>',
        html.escape(_cell(r.get("frames"))),
        html.escape(_cell(r.get("people"))),
        duration,
        variance,
        "" if r["status"] == "failed" else _links(rel, link, people),
        "<br>".join(html.escape(part) for part in (r.get("error") or r.get("notes") or "").split(" | ")),
    ]
    classes = [""] * (len(cells) - 1) + [' class="notes"']
    return "<tr>" + "".join(f"<td{k}>{c}</td>" for k, c in zip(classes, cells, strict=True)) + "</tr>"


def _links(rel: str, link: str, people: Sequence[Path]) -> str:
    """The output cell: the run's report (the folder when it has none), or each person's report of an
    ``--all-people`` run."""
    if people:
        return "<br>".join(
            f'<a href="{html.escape(f"{rel}/{p.parent.name}/report.html")}">'
            f"{html.escape(f'{rel}/{p.parent.name}/report.html')}</a>"
            for p in people
        )
    return f'<a href="{html.escape(link)}">{html.escape(link)}</a>'


def write_summary_html(path: Path, rows: Sequence[dict[str, Any]], title: str = "physiopose batch") -> None:
    """``batch.html``: the same table to read in a browser, with links to each input's report."""
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed")}
    head = (
        "<tr><th>input</th><th>kind</th><th>status</th><th>frames</th><th>people</th><th>duration (s)</th>"
        "<th>bone-length variance, mean (mm²): BlazePose → refined</th><th>output</th><th>error / notes</th></tr>"
    )
    body = "\n".join(_html_row(r, path.parent) for r in rows)
    text = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: left; }}
td {{ vertical-align: top; }} td.notes {{ max-width: 36em; overflow-wrap: anywhere; font-size: 0.9em; }}
.done {{ color: #176f2c; }} .skipped {{ color: #555; }} .failed {{ color: #b00020; font-weight: bold; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>{len(rows)} inputs: {counts["done"]} done, {counts["skipped"]} skipped (finished earlier), {counts["failed"]}
failed. Tracebacks of failed inputs: <code>{LOG_FILE}</code>; the same table: <code>{SUMMARY_CSV}</code>.</p>
<table>
{head}
{body}
</table>
</body></html>
"""
    write_text_atomic(path, text)


# ---------------------------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------------------------
def batch(
    inputs: list[str] = typer.Argument(
        ..., help="Videos, landmark files (.parquet/.pq/.csv/.json), folders (searched recursively) or glob patterns."
    ),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Folder for the inputs' output folders and the table."),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="Local cluster: worker processes, one thread each (default: one per core)."
    ),
    scheduler: str | None = typer.Option(
        None,
        "--scheduler",
        help="Address of an existing Dask scheduler (e.g. tcp://host:8786); its workers need this physiopose "
        "version installed and the same paths to the inputs and OUT.",
    ),
    timeout: float = typer.Option(
        DEFAULT_CONNECT_TIMEOUT_S, "--timeout", min=0.1, help="Seconds to wait for the scheduler and a worker."
    ),
    intrinsics: Path | None = typer.Option(None, "--intrinsics", help="Camera intrinsics for every input (as run)."),
    camera_name: str | None = typer.Option(None, "--camera-name", help="Which camera of the intrinsics file."),
    hfov: float | None = typer.Option(None, "--hfov", help="Horizontal field of view in degrees (as run)."),
    model: str | None = typer.Option(None, "--model", help="BlazePose model for the videos (as run)."),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="Videos: only the first N frames."),
    person: str | None = typer.Option(None, "--person", help="Whom to measure (as run): largest, longest, center…"),
    frames: str | None = typer.Option(None, "--frames", help="Only frames A:B of every input (as run)."),
    no_overlay: bool = typer.Option(False, "--no-overlay", help="Do not write overlay.mp4."),
    no_report: bool = typer.Option(False, "--no-report", help="Do not write report.html."),
    no_people_scan: bool = typer.Option(False, "--no-people-scan", help="Videos: no scan for several people."),
    rotate: int = typer.Option(
        0, "--rotate", help="Videos: turn the frames 0, 90, 180 or 270 degrees clockwise after their rotation tag."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo the inputs finished earlier (replace them)."),
    prior: str = typer.Option(
        "default", "--prior", help="Posture prior for every input (as run): default, none, or a .npz file."
    ),
    all_people: bool = typer.Option(
        False,
        "--all-people",
        help="Refine every person of each input separately into OUT/<name>/person-<id>/ (as run --all-people).",
    ),
) -> None:
    """Run many videos and landmark files on a Dask cluster: each gets the outputs of `run`/`refine` in its own
    folder under OUT; finished ones are skipped; a table OUT/batch.csv and OUT/batch.html. Exit code 1 if any
    input failed (each said in one line; tracebacks in OUT/batch.log)."""
    from physiopose import cli
    from physiopose.runner import prior_name

    options = BatchOptions(
        intrinsics=None if intrinsics is None else str(intrinsics),
        camera_name=camera_name,
        hfov=hfov,
        model=model,
        max_frames=max_frames,
        person=person,
        frames=frames,
        no_overlay=no_overlay,
        no_report=no_report,
        no_people_scan=no_people_scan,
        rotate=rotate,
        overwrite=overwrite,
        prior=prior_name(prior),  # a file's absolute path: the workers may run elsewhere
        all_people=all_people,
    )
    with cli.cli_errors():
        options.check()  # bad options and a bad prior file fail here, not once per input
        result = run_batch(inputs, outdir, options=options, workers=workers, scheduler=scheduler, timeout_s=timeout)
    c = result.counts
    where = f"{result.workers} worker{'s' if result.workers != 1 else ''}" if result.workers else "no work to do"
    typer.echo(
        f"batch: {len(result.rows)} inputs: {c['done']} done, {c['skipped']} skipped (finished earlier), "
        f"{c['failed']} failed; {result.wall_s:.1f} s, {where}. Table: {result.outdir / SUMMARY_CSV}, "
        f"{result.outdir / SUMMARY_HTML}" + (f"; tracebacks: {result.outdir / LOG_FILE}" if c["failed"] else "")
    )
    if c["failed"]:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``batch`` to the main ``physiopose`` command."""
    app.command("batch")(batch)
