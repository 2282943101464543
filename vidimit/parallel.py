"""One plain function over many inputs (videos, episodes): in this process, over worker processes, or as Ray tasks.

Parallelism wraps a stage's per-video or per-episode function from the outside (DESIGN.md, "Round 2"): the stage
stays a plain function that a test calls in-process, and `pmap(fn, items, engine)` returns `[fn(x) for x in items]`,
in input order, whatever the engine. That holds only if each call depends on its own item alone (its seed is in
it): nothing passes from one item to the next, so the number of workers cannot change a result.

- `workers=1`: in this process, one item after the other.
- `workers=N`: N worker processes, started with 'spawn' (a forked torch process can deadlock on its thread pool's
  inherited locks), ignoring Ctrl-C (the parent stops them).

A worker is one core, whatever the engine: torch, OpenMP and OpenCV run on one thread in each worker, and in this
process while `pmap` runs in it. OpenCV's own thread pool would otherwise put one worker on every core (1.6 cores
for one Flapper detection, most of it spinning: 4 s of system time in 9 s), and N workers would fight over the
cores instead of adding theirs: 2 workers were 1.29x one, and are 2.0x one with this (BENCHMARKS.md, issue 13).
- `ray="auto"`: the same function as Ray tasks on a local Ray instance started here (the optional extra
  `vidimit[ray]`); `ray=ADDRESS`: on a running cluster (`ray start --head` prints its address), whose workers
  must have vidimit installed. An already initialised Ray (`ray.init(...)` by the caller) is used as it is.
  Ray does the scheduling; there is no queue or RPC of ours.

`make_engine` checks everything (the worker count, that Ray is installed, that the address answers) before the
command writes anything, so bad input is one InputError.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

from vidimit.errors import InputError

T = TypeVar("T")
R = TypeVar("R")

RAY_EXTRA = "pip install 'vidimit[ray]'"
_RAY_STARTED_HERE = False  # whether this process started the Ray instance it uses (then it shuts it down at exit)


def default_workers() -> int:
    """The cores this process may run on (its affinity mask where the OS has one, else os.cpu_count())."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class Engine:
    """How `pmap` runs: `workers` processes (1: in this process), or Ray tasks when `ray` is set ("auto" or an
    address). Not part of any result: the same items give the same results on every engine."""

    workers: int = 1
    ray: str | None = None

    def describe(self) -> str:
        if self.ray:
            return "Ray (local instance)" if self.ray == "auto" else f"Ray at {self.ray}"
        return "in process" if self.workers == 1 else f"{self.workers} worker processes"


def make_engine(workers: int | None = None, ray: str | None = None, *, warm: bool = True) -> Engine:
    """Check --workers / --ray and return the engine (InputError before anything is written).

    workers None: the machine's cores. ray: None, "auto" (start a local Ray instance) or ADDRESS (host:port or
    ray://host:port of a running cluster); Ray is connected here, so an address that does not answer fails now.
    warm: with several workers, start their processes now, in the background, so their start-up (~0.5 s each:
    an interpreter, numpy, OpenCV) overlaps with what the command does before its first `pmap` (checking every
    video, building the detector) instead of adding to it; that `pmap` takes them over.
    """
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"--workers must be a whole number >= 1 (worker processes; default: this machine's "
                         f"{default_workers()} cores), got {workers!r}")
    if ray is not None:
        ray = str(ray).strip()
        if not ray:
            raise InputError("--ray needs 'auto' (start a local Ray instance) or a cluster ADDRESS (host:port)")
        _connect_ray(ray)
    engine = Engine(workers=int(workers), ray=ray)
    if warm and ray is None and engine.workers > 1:
        _warm_pool(engine.workers)
    return engine


_WARM: dict[int, Any] = {}  # workers -> a started ProcessPoolExecutor that the next pmap with that many takes over
_HELD: list[Any] = []  # the pool every pmap with worker processes uses while `held` is open (at most one)


def _new_pool(workers: int) -> Any:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker)


def _ready() -> int:
    return os.getpid()


def _warm_pool(workers: int) -> None:
    if workers in _WARM:
        return
    if not _WARM:
        import atexit

        atexit.register(_close_warm)
    ex = _new_pool(workers)
    for _ in range(workers):  # each submit to a pool with no idle worker starts one more process (not waited for)
        ex.submit(_ready)
    _WARM[workers] = ex


def _close_warm() -> None:
    """At exit, the warm pools nothing took over are shut down while the interpreter is whole: one left for the
    module teardown is collected after concurrent.futures' own globals are gone, and its callback then prints an
    'Exception ignored ... weakref_cb' (the end of the test suite's run)."""
    while _WARM:
        _WARM.popitem()[1].shutdown(wait=False, cancel_futures=True)


def picklable(obj: Any) -> bool:
    """Whether `obj` can travel to a worker process (a callable's local class cannot): a stage plays in its own
    process instead of failing in a worker."""
    import pickle

    try:
        pickle.dumps(obj)
    except Exception:
        return False
    return True


def add_parallel_args(p: Any, what: str, tasks: str | None = None) -> None:
    """--workers N and --ray auto|ADDRESS on an argparse parser; `what` says what they spread ("videos are
    detected"), `tasks` what becomes Ray tasks (default: what's first word)."""
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"worker processes the {what} in (default: this machine's cores, {default_workers()}); the "
                        "results do not depend on it")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                   help=f"run the {tasks or what.split()[0]} as Ray tasks instead: auto starts a local Ray instance, "
                        "ADDRESS (host:port) joins a running cluster; needs the optional extra: " + RAY_EXTRA)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise InputError(f"--ray needs Ray, an optional extra that is not installed: {RAY_EXTRA}") from None
    return ray


def _host_port(address: str) -> tuple[str, int]:
    """host:port of a Ray address (host:port, ray://host:port; Ray's client port 10001 when none is given)."""
    rest = address.split("://", 1)[1] if "://" in address else address
    rest = rest.split("/", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, "10001" if address.startswith("ray://") else "6379"
    try:
        return host.strip("[]") or "127.0.0.1", int(port)
    except ValueError:
        raise InputError(f"--ray {address!r}: expected auto or HOST:PORT (e.g. 10.0.0.5:6379)") from None


def _connect_ray(address: str, timeout_s: float = 5.0) -> None:
    """ray.init once per process: a new local instance for "auto", else the cluster at `address`."""
    global _RAY_STARTED_HERE

    ray = _import_ray()
    if ray.is_initialized():
        return
    if address != "auto":
        host, port = _host_port(address)
        try:  # a quick answer for an address where nothing listens (ray.init would retry for a long time)
            with socket.create_connection((host, port), timeout=timeout_s):
                pass
        except OSError as e:
            raise InputError(f"--ray {address}: no Ray cluster answers there ({e.strerror or e}); start one with "
                             "`ray start --head`, or use --ray auto for a local one") from None
    import logging

    try:
        if address == "auto":
            ray.init(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
            _RAY_STARTED_HERE = True
            import atexit

            atexit.register(ray.shutdown)
        else:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except Exception as e:  # a version mismatch, a refused handshake: one line, not Ray's traceback
        raise InputError(f"--ray {address}: could not start or join Ray ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None


def _one_thread(torch: bool = True) -> int:
    """Put OpenCV (and torch, where this process has imported it and `torch`) on one thread; return OpenCV's
    former count."""
    import sys

    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    if torch and "torch" in sys.modules:  # pragma: no cover - a spawned worker has not imported it yet
        sys.modules["torch"].set_num_threads(1)
    return before


def _init_worker() -> None:
    """In each worker process: one thread for torch / OpenMP / OpenCV (N processes on N cores), Ctrl-C left to the
    parent."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[var] = "1"  # read by torch / numba when they are first imported (not here: seconds per worker)
    _one_thread()


def pmap(fn: Callable[[T], R], items: Sequence[T], engine: Engine | None = None, *, desc: str = "",
         unit: str = "item", progress: bool = True, each: Callable[[int, R], None] | None = None) -> list[R]:
    """`[fn(x) for x in items]` on `engine`, in input order, with a progress bar over the items as they finish.

    fn must be a module-level function (worker processes and Ray import it by name) and its items picklable.
    The first item that raises stops the rest (pending ones are cancelled) and its exception is raised here.
    each(i, result): called here as each item's result arrives (in the order they finish), for a caller's own
    progress (refine's bar counts env steps, not episodes).
    """
    engine = engine or Engine()
    items = list(items)
    if not items:
        return []
    from tqdm import tqdm

    bar = tqdm(total=len(items), desc=desc or getattr(fn, "__name__", "tasks"), unit=unit, leave=False,
               disable=not progress or len(items) < 2)
    try:
        if engine.ray:
            return _pmap_ray(fn, items, engine.ray, bar, each)
        if engine.workers == 1 or len(items) == 1:
            return _pmap_here(fn, items, bar, each)
        return _pmap_processes(fn, items, min(engine.workers, len(items)), bar, each)
    finally:
        bar.close()


@contextmanager
def held(engine: Engine | None) -> Iterator[None]:
    """Inside, every pmap with worker processes uses one pool, started here and shut down at the end, instead of a
    pool of its own: a stage that maps many times over small batches (refine: two maps a round, 20 episodes each)
    then pays the workers' start (an interpreter, torch: ~2 s each on a busy machine) once, not per map. A map that
    fails or is interrupted stops the pool's workers as usual and lets it go: a map after it gets a pool of its own."""
    if engine is None or engine.ray or engine.workers < 2 or _HELD:
        yield  # in process, Ray (it keeps its own workers), or already held by an enclosing stage
        return
    _HELD.append(_WARM.pop(engine.workers, None) or _new_pool(engine.workers))
    for _ in range(engine.workers):  # start them now, so they import while the caller does its first work
        _HELD[0].submit(_ready)
    try:
        yield
    finally:
        while _HELD:
            _HELD.pop().shutdown(wait=False, cancel_futures=True)


def fails_there(fn: Callable[[T], Any], item: T, engine: Engine | None) -> Exception | None:
    """What `fn(item)` raises in one of the engine's workers (None: it ran there, or the engine is this process).

    A worker is a fresh interpreter: what the caller set up in this process alone is not there (an env that
    `gymnasium.register` added under `if __name__ == "__main__":`), so a stage whose every task needs it would fail
    in its first task, after its work so far. A stage probes once and plays in its own process instead. Called
    inside the caller's `held(engine)`, the probe's worker is one of the pool the work then uses."""
    if engine is None or (engine.ray is None and engine.workers < 2):
        return None
    from tqdm import tqdm

    bar = tqdm(total=1, disable=True)
    try:
        with held(engine):
            if engine.ray:
                _pmap_ray(fn, [item], engine.ray, bar, None)
            else:
                _pmap_processes(fn, [item], engine.workers, bar, None)
    except Exception as e:  # Ctrl-C is not a failure of the probe
        return e
    finally:
        bar.close()
    return None


def _pmap_here(fn: Callable[[T], R], items: list[T], bar: Any, each: Callable[[int, R], None] | None) -> list[R]:
    """In this process, one core like any worker: OpenCV on one thread while it runs (torch's count is the
    stage's own business: evaluation and detection set theirs), restored after."""
    import cv2

    before = _one_thread(torch=False)
    try:
        out = []
        for i, x in enumerate(items):
            out.append(fn(x))
            bar.update(1)
            if each is not None:
                each(i, out[-1])
        return out
    finally:
        cv2.setNumThreads(before)


def _pmap_processes(fn: Callable[[T], R], items: list[T], workers: int, bar: Any,
                    each: Callable[[int, R], None] | None) -> list[R]:
    from concurrent.futures import FIRST_COMPLETED, wait

    held_pool = bool(_HELD)
    # a pool is used by one pmap, then shut down, unless `held` keeps one for several
    ex = _HELD[0] if held_pool else _WARM.pop(workers, None) or _new_pool(workers)
    futures = [ex.submit(fn, x) for x in items]
    index = {f: i for i, f in enumerate(futures)}
    ok = False
    try:
        pending = set(futures)
        while pending:
            # each result as it arrives (FIRST_EXCEPTION would wait for all of them unless one fails, and the
            # bar and `each` would see nothing until the end)
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            bar.update(len(done))
            for f in done:
                if f.exception() is not None:
                    # the first failure in input order among those finished, so a bad video is named as one
                    # worker would name it
                    first = min((g for g in done if g.exception() is not None), key=index.__getitem__)
                    raise first.exception()  # type: ignore[misc]
            if each is not None:
                for f in sorted(done, key=index.__getitem__):
                    each(index[f], f.result())
        ok = True
        return [f.result() for f in futures]
    finally:
        if ok:  # every result is in: the idle workers exit on their own (or wait for the next map), nothing to wait for
            if not held_pool:
                ex.shutdown(wait=False)
        else:  # an error or Ctrl-C: do not wait for the other items
            procs = list(getattr(ex, "_processes", {}).values())
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=10)
            if held_pool:  # stopped: no longer the held pool (a later map gets its own)
                _HELD.clear()
        ex = None  # an exception raised from here keeps this frame alive in its traceback: not the pool with it


def _pmap_ray(fn: Callable[[T], R], items: list[T], address: str, bar: Any,
              each: Callable[[int, R], None] | None) -> list[R]:
    _connect_ray(address)
    import ray

    task = ray.remote(num_cpus=1)(_ray_call)
    fn_ref = ray.put(fn)
    refs = [task.remote(fn_ref, x) for x in items]
    index = {r: i for i, r in enumerate(refs)}
    try:
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            got = ray.get(done)
            bar.update(len(done))
            if each is not None:
                for r, res in zip(done, got, strict=True):
                    each(index[r], res)
        return ray.get(refs)
    except BaseException as e:
        for r in refs:
            ray.cancel(r, force=True)
        cause = getattr(e, "cause", None)  # a RayTaskError: raise the task's own exception (one line for InputError)
        if isinstance(e, ray.exceptions.RayTaskError) and isinstance(cause, BaseException):
            raise cause from None
        raise


def _ray_call(fn: Callable[[T], R], x: T) -> R:
    """A Ray task: fn(x) on one core (Ray sets OMP_NUM_THREADS=1 for a 1-CPU task; torch and OpenCV are told too)."""
    _one_thread()
    return fn(x)
