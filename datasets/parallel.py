"""Running frame tasks: in process, on a spawn process pool, or on Dask distributed.

A :class:`FrameTask` carries only the dataset path, the producer's import path, the
scenario as canonical JSON, a few consecutive frame indices and the dataset holder's
:class:`~lunarsim.datasets.atomic.WriteFence` - never arrays. The worker
(:func:`run_task`) rebuilds the scenario, asks its per-process cached producer context for
each frame and writes the frame's files and done marker itself (atomically, each rename
fenced), returning the small marker dicts. Bytes therefore depend on neither the worker
count nor the order.

The producer's *shared state* (``shared_state(scenario)``, e.g. the frame plan: a pure
function of the scenario) is built once in the parent and handed to every worker (pool
initialiser, Dask ``scatter``), so a worker does not rebuild it.

Executors
---------
- ``workers == 1`` and no scheduler: in this process (easy to debug, no start-up cost).
- no scheduler: :class:`concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start
  method (drjit's thread pool does not survive ``fork``). Its workers die with the parent
  (``PR_SET_PDEATHSIG`` on Linux, plus a parent watchdog thread), ignore Ctrl-C (the parent
  stops them after their current frame, so an interrupted run is one line and resumable),
  and never write once the parent is gone (the fence).
- ``scheduler="local"``: a Dask ``LocalCluster`` of ``workers`` processes, one thread each.
- ``scheduler="tcp://host:port"``: an existing Dask cluster; its workers must import
  lunarsim and the producer, and see the dataset directory (shared file system).

``workers=None`` chooses the count from the job (:func:`choose_workers`): a spawned worker
costs :data:`WORKER_STARTUP_S` before its first frame, so small jobs run in this process.

Each worker initialises itself lazily before its first frame: ``threads`` (drjit threads
per worker) goes to ``lunarsim.render.backend.init(threads=...)`` when the producer says
``uses_renderer = True``; producers that need no renderer never import Mitsuba.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from lunarsim.errors import ConfigError, LunarsimError

from . import manifest as mf
from .atomic import FencedOut, WriteFence
from .producer import load_producer, prepare_context, shared_state

log = logging.getLogger(__name__)

MAX_CHUNK = 16
#: Wall time a spawned worker needs before it can start its first frame [s]: interpreter,
#: imports (numpy, scipy, lunarsim, Mitsuba), backend initialisation, unpickling the shared
#: plan. Measured on the 2-core reference machine: 4.4 s; the default worker count weighs it.
WORKER_STARTUP_S = 5.0
#: Frame cost assumed for producers that give no ``frame_cost_s`` [s].
DEFAULT_FRAME_COST_S = 1.0
#: How often a pool worker checks that its parent is alive [s] (where PDEATHSIG is missing).
WATCHDOG_PERIOD_S = 0.5


@dataclass(frozen=True)
class FrameTask:
    """One unit of work: consecutive frames of one dataset (picklable, small)."""

    root: str
    producer: str
    """Import path ``module:attr`` of the producer factory."""
    scenario_json: str
    indices: tuple[int, ...]
    threads: int | None = None
    uses_renderer: bool = False
    fsync: bool = True
    fence: WriteFence | None = None
    """Identity of the run holding the dataset; renames are refused once it no longer does."""


# --------------------------------------------------------------------------- worker side

_STATE: dict[str, Any] = {}
_STATE_LOCK = threading.Lock()


def init_worker(threads: int | None, uses_renderer: bool) -> None:
    """Per-process set-up (idempotent): the render backend with ``threads`` drjit threads."""
    if _STATE.get("init"):
        return
    if uses_renderer:
        from lunarsim.render import backend

        backend.init(threads=threads)
    _STATE["init"] = True


def _set_parent_death_signal() -> None:
    """Linux: have the kernel SIGKILL this process when its parent dies (prctl)."""
    import ctypes
    import ctypes.util

    pr_set_pdeathsig = 1
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux: the watchdog remains
        log.debug("prctl(PR_SET_PDEATHSIG) unavailable; relying on the parent watchdog")


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(70)  # orphaned: never keep writing without the parent
        time.sleep(WATCHDOG_PERIOD_S)


def _init_pool_worker(parent_pid: int, stop, threads: int | None, uses_renderer: bool, shared) -> None:
    """Initialiser of a pool worker (runs before its first task).

    Ctrl-C is the parent's to handle: the worker ignores SIGINT (it was born with SIGINT
    blocked, see :func:`_sigint_deferred`, so a Ctrl-C during its start-up is dropped too).
    It dies with its parent: PDEATHSIG, and a watchdog thread where the kernel has none.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    _set_parent_death_signal()
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(70)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="lunarsim-parent-watchdog",
                     daemon=True).start()
    _STATE.update(pool_worker=True, stop=stop, shared=shared)
    init_worker(threads, uses_renderer)


def _context(task: FrameTask, shared: Any):
    """(producer, scenario, context) for a task, cached per process (the last scenario)."""
    key = (task.producer, task.scenario_json)
    cached = _STATE.get("ctx")
    if cached is not None and cached[0] == key:
        return cached[1]
    from lunarsim.config import validate

    producer = load_producer(task.producer)
    scenario = validate(json.loads(task.scenario_json), source="<task scenario>")
    value = (producer, scenario, prepare_context(producer, scenario, shared))
    _STATE["ctx"] = (key, value)
    return value


def _stopping() -> bool:
    stop = _STATE.get("stop")
    return stop is not None and stop.is_set()


def run_task(task: FrameTask, shared: Any = None) -> list[dict[str, Any]]:
    """Produce and write the frames of a task; return their done markers.

    ``shared`` is the producer's shared state (a pool worker got it from its initialiser).
    A pool worker stops after the current frame when the parent asks (Ctrl-C), and exits at
    once when the fence says it no longer holds the dataset.
    """
    from .writer import GenerationError, write_frame

    if shared is None:
        shared = _STATE.get("shared")
    with _STATE_LOCK:  # a Dask worker may run several tasks in threads: one at a time
        init_worker(task.threads, task.uses_renderer)
        producer, scenario, ctx = _context(task, shared)
        root = Path(task.root)
        out = []
        for i in task.indices:
            if _stopping():
                break
            try:
                frame = producer.produce(ctx, scenario, i)
                out.append(write_frame(root, i, frame, scenario.output, fsync=task.fsync, fence=task.fence))
            except FencedOut:
                if _STATE.get("pool_worker"):
                    os._exit(75)  # orphan of a dead or replaced run: stop, write nothing
                raise
            except LunarsimError as e:
                if str(e).startswith(f"frame {i}:"):
                    raise
                raise type(e)(f"frame {i}: {e}") from e
            except Exception as e:
                log.debug("frame %d failed", i, exc_info=True)
                raise GenerationError(f"frame {i}: producer failed: {type(e).__name__}: {e}") from e
        return out


# --------------------------------------------------------------------------- parent side


def make_tasks(root: Path, spec: str, scenario, todo: list[int], *, chunk: int, threads: int | None,
               uses_renderer: bool, fsync: bool, fence: WriteFence | None = None,
               key=None) -> list[FrameTask]:
    """Split ``todo`` into runs of consecutive indices of at most ``chunk`` frames; with
    ``key(index)`` (the producer's ``task_key``, e.g. the terrain patch) a run never spans
    two keys, so a worker builds a patch only for the tasks that need it."""
    sj = mf.canonical_json(mf.scenario_tree(scenario))
    tasks, run = [], []
    for i in todo:
        if run and (i != run[-1] + 1 or len(run) >= chunk or (key is not None and key(i) != key(run[-1]))):
            tasks.append(run)
            run = []
        run.append(i)
    if run:
        tasks.append(run)
    where = str(Path(root).resolve())  # workers may run elsewhere (another cwd)
    return [FrameTask(where, spec, sj, tuple(r), threads, uses_renderer, fsync, fence) for r in tasks]


def _chunk_size(producer, n_todo: int, workers: int) -> int:
    c = getattr(producer, "chunk_frames", None)
    if c is not None:
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ConfigError(f"producer chunk_frames = {c!r}: expected an integer >= 1")
        return c
    return max(1, min(MAX_CHUNK, math.ceil(n_todo / (4 * workers))))


def choose_workers(n_frames: int, cores: int, frame_cost_s: float, *,
                   startup_s: float = WORKER_STARTUP_S) -> int:
    """The worker count with the least estimated wall time for a job.

    ``w = 1`` runs in this process: ``n * cost``. ``w >= 2`` spawns workers that each pay
    ``startup_s`` first and share the cores: ``startup_s + ceil(n / w) * cost * max(1, w / cores)``.

    Parameters
    ----------
    n_frames : int
        Frames to produce.
    cores : int
        CPU cores available.
    frame_cost_s : float
        Wall time of one frame on one core [s].
    """
    best, best_t = 1, n_frames * frame_cost_s
    for w in range(2, min(cores, n_frames) + 1):
        t = startup_s + math.ceil(n_frames / w) * frame_cost_s * max(1.0, w / cores)
        if t < 0.9 * best_t:  # parallel only for a clear gain
            best, best_t = w, t
    return best


def _frame_cost(producer, scenario) -> float:
    f = getattr(producer, "frame_cost_s", None)
    cost = f(scenario) if callable(f) else DEFAULT_FRAME_COST_S
    return float(cost) if cost and math.isfinite(cost) and cost > 0 else DEFAULT_FRAME_COST_S


_SCHEMES = ("tcp://", "tls://", "inproc://", "ws://", "wss://", "ucx://")


def check_options(workers: int | None, threads: int | None, scheduler: str | None) -> None:
    """Validate the parallelism options before anything is written."""
    for flag, v in (("--workers", workers), ("--threads", threads)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ConfigError(f"{flag} = {v!r}: expected an integer >= 1")
    if scheduler is not None and scheduler != "local" and not (
        isinstance(scheduler, str) and scheduler.startswith(_SCHEMES)
    ):
        raise ConfigError(
            f"--scheduler = {scheduler!r}: expected 'local' or an address like tcp://host:8786"
        )


class FrameRunner:
    """The executor of one generation job (in process, pool or Dask), chosen from its size.

    Created once the frame plan is known and *started* before the parent's remaining
    serial work (static tables), so that spawned workers import and initialise meanwhile;
    :meth:`run` then feeds them the frame tasks. Use as a context manager (the pool is shut
    down on exit, cleanly on Ctrl-C).

    Parameters
    ----------
    producer, spec, scenario
        The producer object, its import path (``module:attr``) and the scenario.
    n_frames : int
        Frames the job expects to produce (chooses the worker count when ``workers`` is None).
    workers, scheduler, threads
        As :func:`lunarsim.datasets.generate`.
    """

    def __init__(self, producer, spec: str, scenario, n_frames: int, *, workers: int | None = None,
                 scheduler: str | None = None, threads: int | None = None):
        from .writer import available_cores

        check_options(workers, threads, scheduler)
        self.producer, self.spec, self.scenario, self.scheduler = producer, spec, scenario, scheduler
        cores = available_cores()
        if workers is None:
            local = scheduler is None or scheduler == "local"
            cost = _frame_cost(producer, scenario)
            workers = choose_workers(max(n_frames, 1), cores, cost) if local else cores
            log.info("%d worker(s) for %d frames (~%.2g s each) on %d cores", workers, n_frames, cost, cores)
        self.workers = workers
        self.threads = threads or max(1, cores // workers)
        self.uses_renderer = bool(getattr(producer, "uses_renderer", False))
        self.shared = shared_state(producer, scenario)
        self._pool = None
        self._stop = None
        self._busy = False  # frame tasks were sent to the pool
        self._dask: _Dask | None = None

    @property
    def uses_pool(self) -> bool:
        return self.scheduler is None and self.workers > 1

    def start(self) -> FrameRunner:
        """Spawn the pool workers, or start the Dask cluster, now (in process: nothing)."""
        if self.scheduler is not None and self._dask is None:
            self._dask = _Dask(self.scheduler, self.workers)
            self._dask.warm_up(self.spec, self.threads, self.uses_renderer)
        if self.uses_pool and self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("spawn")
            self._stop = ctx.Event()
            try:
                with _sigint_deferred():
                    self._pool = ProcessPoolExecutor(
                        max_workers=self.workers, mp_context=ctx, initializer=_init_pool_worker,
                        initargs=(os.getpid(), self._stop, self.threads, self.uses_renderer, self.shared),
                    )
                    for _ in range(self.workers):  # a submit spawns a worker while none is idle
                        self._pool.submit(_warm_up, self.spec, self.threads, self.uses_renderer)
            except BaseException:  # Ctrl-C while spawning (raised once they all are)
                self.close(ok=False)
                raise
        return self

    def close(self, *, ok: bool = True) -> None:
        """Shut the pool down: wait for the workers; on an error or Ctrl-C they stop after
        their current frame (and are terminated at once if no frame task was sent yet)."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            _shutdown_pool(pool, self._stop, ok, terminate=not ok and not self._busy)
        if self._dask is not None:
            dask, self._dask = self._dask, None
            dask.close()

    def __enter__(self) -> FrameRunner:
        return self.start()

    def __exit__(self, exc_type, *exc) -> None:
        self.close(ok=exc_type is None)

    def run(self, root: Path, todo: list[int], *, progress: bool | None, total: int, initial: int,
            fsync: bool, fence: WriteFence | None = None) -> Iterator[list[dict[str, Any]]]:
        """Produce the frames ``todo``; yield the markers of each finished task (any order)."""
        from tqdm import tqdm

        from .writer import progress_default

        if not todo:
            return
        key = getattr(self.producer, "task_key", None)
        tasks = make_tasks(root, self.spec, self.scenario, todo,
                           chunk=_chunk_size(self.producer, len(todo), self.workers), threads=self.threads,
                           uses_renderer=self.uses_renderer, fsync=fsync, fence=fence,
                           key=partial(key, self.scenario) if callable(key) else None)
        show = progress_default() if progress is None else progress
        bar = tqdm(total=total, initial=initial, unit="frame", desc=root.name, disable=not show,
                   dynamic_ncols=True, smoothing=0.1)
        try:
            if self.scheduler is not None:
                it = self.start()._dask.run(tasks, self.shared)
            elif not self.uses_pool:
                it = map(partial(run_task, shared=self.shared), tasks)
            else:
                it = self._run_pool(tasks)
            for entries in it:
                bar.update(len(entries))
                yield entries
        finally:
            bar.close()

    def _run_pool(self, tasks: list[FrameTask]) -> Iterator[list[dict[str, Any]]]:
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        from .writer import GenerationError

        self.start()
        self._busy = True
        try:
            with _sigint_deferred():
                futures = {self._pool.submit(run_task, t): t for t in tasks}
        except BrokenProcessPool:
            raise GenerationError("a worker process died while starting; nothing was produced: rerun") from None
        for f in as_completed(futures):
            try:
                res = f.result()
            except BrokenProcessPool:
                t = futures[f]
                raise GenerationError(
                    f"a worker process died (frames {t.indices[0]}..{t.indices[-1]} or "
                    "others in flight); the frames finished so far are kept: rerun with --resume"
                ) from None
            yield res


def run_frames(root: Path, spec: str, scenario, todo: list[int], *, producer, workers: int | None,
               scheduler: str | None, threads: int | None, progress: bool | None, total: int,
               initial: int, fsync: bool, fence: WriteFence | None = None) -> Iterator[list[dict[str, Any]]]:
    """Run the frames ``todo`` on a :class:`FrameRunner` of their own; yield the markers of
    each finished task (any order)."""
    with FrameRunner(producer, spec, scenario, len(todo), workers=workers, scheduler=scheduler,
                     threads=threads) as runner:
        yield from runner.run(root, todo, progress=progress, total=total, initial=initial,
                              fsync=fsync, fence=fence)


def _warm_up(spec: str, threads: int | None, uses_renderer: bool) -> int:
    """A worker's first task, sent while the parent still works: initialise the backend and
    import the producer (and, in a pool, have the worker spawned at all)."""
    init_worker(threads, uses_renderer)
    load_producer(spec)
    return os.getpid()


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold Ctrl-C while worker processes are being spawned.

    SIGINT is blocked in this (main) thread, so the children are born with it blocked (a
    Ctrl-C reaching the whole process group cannot interrupt their start-up with a
    traceback); a Ctrl-C meanwhile is recorded and raised as KeyboardInterrupt on exit,
    once the spawning is over and the pool can be shut down cleanly.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending one lands in got
        signal.signal(signal.SIGINT, old)
    if got:
        raise KeyboardInterrupt


def _shutdown_pool(ex, stop, ok: bool, *, terminate: bool = False) -> None:
    """Drop queued tasks and let the running ones finish their current frame (a frame is
    written completely or not at all); with ``terminate`` (nothing written yet) or on a
    second Ctrl-C meanwhile the workers are terminated instead."""
    if not ok:
        stop.set()
    if terminate:
        _terminate(ex)
    try:
        ex.shutdown(wait=True, cancel_futures=not ok)
    except KeyboardInterrupt:
        _terminate(ex)
        raise


def _terminate(ex) -> None:
    """Terminate a ProcessPoolExecutor's workers (its private process table; Python < 3.14
    has no public way)."""
    for p in list((getattr(ex, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            p.terminate()


@contextlib.contextmanager
def _quiet_distributed() -> Iterator[None]:
    """Dask's INFO chatter (scheduler, nannies) only with ``-v``: stderr stays one line."""
    dlog = logging.getLogger("distributed")
    old = dlog.level
    if not log.isEnabledFor(logging.INFO):
        dlog.setLevel(logging.WARNING)
    try:
        yield
    finally:
        dlog.setLevel(old)


class _Dask:
    """A Dask client (and for ``"local"`` its LocalCluster of ``workers`` processes), opened by
    :meth:`FrameRunner.start` so that the cluster starts while the parent still works."""

    def __init__(self, scheduler: str, workers: int):
        try:
            from distributed import Client, LocalCluster
        except ImportError as e:  # pragma: no cover - dask[distributed] is a dependency
            raise ConfigError(f"--scheduler {scheduler!r}: dask.distributed is not installed ({e})") from None
        self.scheduler = scheduler
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(_quiet_distributed())
        try:
            if scheduler == "local":
                cluster = self._stack.enter_context(LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                    host="127.0.0.1"))
                self.client = self._stack.enter_context(Client(cluster))
            else:
                try:
                    self.client = self._stack.enter_context(Client(scheduler, timeout="20s"))
                except OSError as e:
                    raise ConfigError(f"--scheduler {scheduler!r}: cannot connect to the Dask scheduler ({e})") from None
        except BaseException:
            self._stack.close()
            raise

    def close(self) -> None:
        self._stack.close()

    def warm_up(self, spec: str, threads: int | None, uses_renderer: bool) -> None:
        """Have every worker initialise itself now (results are not awaited)."""
        self._warm = [  # kept: Dask forgets (cancels) a task whose future is dropped
            self.client.submit(_warm_up, spec, threads, uses_renderer, pure=False, workers=[w],
                               allow_other_workers=False)
            for w in self.client.scheduler_info().get("workers", {})
        ]

    def run(self, tasks: list[FrameTask], shared: Any) -> Iterator[list[dict[str, Any]]]:
        from distributed import as_completed

        from .writer import GenerationError

        client = self.client
        kwargs = {} if shared is None else {"shared": client.scatter(shared, broadcast=True)}
        futures = client.map(run_task, tasks, pure=False, **kwargs)
        try:
            for _, res in as_completed(futures, with_results=True):
                yield res
        except LunarsimError:
            raise
        except Exception as e:
            raise GenerationError(
                f"Dask run failed ({type(e).__name__}: {e}); the frames finished so far are "
                "kept: rerun with --resume"
            ) from e
        finally:
            client.cancel(futures)
