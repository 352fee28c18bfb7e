"""Executors for sweeps and Monte Carlo studies: local processes or Dask, with resume.

A sweep is a list of :class:`Task` objects, each a stable string ``key`` and a picklable
``payload``. :func:`run_tasks` calls a module-level function ``fn(payload, seed)`` for every
task and returns the results in task order. Three guarantees hold whichever executor runs
the tasks:

* **Determinism.** The random stream of a task depends only on the root seed and the task
  key, never on the worker, the executor or the order of completion:

  .. math::

     s_k = \\mathrm{SeedSequence}\\big(\\text{entropy}=s_0,\\;
           \\text{spawn\\_key}=\\mathrm{words}_{32}(\\mathrm{SHA256}(k))\\big),

  where :math:`s_0` is the root seed and :math:`k` the key. The task receives
  :math:`s_k`; ``numpy.random.default_rng(seed)`` gives its generator.
* **Resume.** Each finished task's result is written atomically under the store directory
  as ``<hash>.pkl``, with ``hash = SHA256(key, function, payload, root seed)``. A rerun
  loads those results and calls ``fn`` only for the missing ones, so a sweep interrupted
  half way (crash, ``Ctrl-C``, a failed task) resumes without redoing finished work, and a
  changed payload (different plan, trials, settings) is recomputed rather than reused.
* **Atomic files.** :func:`atomic_write_bytes` writes to a temporary file in the target
  directory, ``fsync`` s it and ``os.replace`` s it over the target, so a crash never leaves
  a half-written file.

Executors: :class:`LocalExecutor` (``concurrent.futures.ProcessPoolExecutor`` with the
``spawn`` start method, or in-process when ``workers=1``) and :class:`DaskExecutor`
(``dask.distributed``; an existing scheduler by address, or a ``LocalCluster``). Dask is an
optional extra, imported only when a :class:`DaskExecutor` is started
(``pip install 'bilevel[dask]'``).

The stored results are pickles written by this module; only load stores you wrote.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pickle
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.errors import BilevelError, InvalidInputError
from bilevel.io import write_bytes, write_text

__all__ = [
    "EXECUTORS",
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "MissingDependencyError",
    "ResultStore",
    "Task",
    "TaskError",
    "atomic_write_bytes",
    "atomic_write_text",
    "make_executor",
    "run_tasks",
    "stable_hash",
    "task_hash",
    "task_seed",
]

#: Names accepted by :func:`make_executor` (and ``--executor`` on the command line).
EXECUTORS = ("local", "dask")

TaskFn = Callable[[Any, np.random.SeedSequence], Any]



class MissingDependencyError(BilevelError, ImportError):
    """An optional dependency is not installed; the message names the pip extra."""


class TaskError(BilevelError, RuntimeError):
    """A task function raised. ``key`` names the task; the original is ``__cause__``."""

    def __init__(self, key: str, error: BaseException):
        self.key = key
        self.error = error
        super().__init__(f"task {key!r} failed: {type(error).__name__}: {error}")


def require(module: str, extra: str, purpose: str) -> Any:
    """Import ``module`` or raise :class:`MissingDependencyError` naming the pip extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise MissingDependencyError(
            f"{purpose} needs the optional dependency {module!r}; "
            f"install it with: pip install 'bilevel[{extra}]'"
        ) from exc


# ----------------------------------------------------------------------------- atomic files


# the atomic writers live in bilevel.io; these names are kept for the executor API
atomic_write_bytes = write_bytes
atomic_write_text = write_text


# ----------------------------------------------------------------------------- hashing, seeds


def _canonical(obj: Any) -> Any:
    """A JSON-serialisable, order-independent description of ``obj`` for hashing."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return {"__float__": obj.hex()} if math.isfinite(obj) else {"__float__": repr(obj)}
    if isinstance(obj, np.generic):
        return _canonical(obj.item())
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {
            "__ndarray__": hashlib.sha256(arr.tobytes()).hexdigest(),
            "dtype": arr.dtype.str,
            "shape": list(arr.shape),
        }
    if isinstance(obj, os.PathLike):
        return {"__path__": os.fspath(obj)}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                  if f.metadata.get("hash", True)}
        return {"__dataclass__": f"{type(obj).__module__}.{type(obj).__qualname__}", **fields}
    if isinstance(obj, Mapping):
        return {"__mapping__": sorted([json.dumps(_canonical(k), sort_keys=True),
                                       _canonical(v)] for k, v in obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return {"__set__": sorted(json.dumps(_canonical(v), sort_keys=True) for v in obj)}
    raise InvalidInputError(
        "payload",
        f"cannot hash an object of type {type(obj).__name__}; use None, bool, int, float, "
        "str, numpy arrays, paths, dataclasses, mappings, lists or tuples of those",
    )


def stable_hash(obj: Any) -> str:
    """SHA-256 hex digest of ``obj`` that is stable across processes and runs.

    Unlike :func:`hash`, it does not depend on ``PYTHONHASHSEED``; floats are hashed
    bit-exactly and arrays by dtype, shape and bytes. Dataclass fields declared with
    ``field(metadata={"hash": False})`` (e.g. a source path) are left out.
    """
    text = json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _check_key(key: Any) -> str:
    if not isinstance(key, str) or not key:
        raise InvalidInputError("task.key", f"must be a non-empty string, got {key!r}")
    return key


def _check_seed(root_seed: Any) -> int:
    if isinstance(root_seed, bool) or not isinstance(root_seed, (int, np.integer)):
        raise InvalidInputError("root_seed", f"must be a non-negative integer, got {root_seed!r}")
    if root_seed < 0:
        raise InvalidInputError("root_seed", f"must be a non-negative integer, got {root_seed}")
    return int(root_seed)


def task_seed(root_seed: int, key: str) -> np.random.SeedSequence:
    """Seed sequence of one task, from the root seed and the task key only.

    Parameters
    ----------
    root_seed : int
        Non-negative root seed of the sweep.
    key : str
        Stable task key.

    Returns
    -------
    numpy.random.SeedSequence
        ``SeedSequence(root_seed, spawn_key=words)`` where ``words`` are the eight 32-bit
        words of ``SHA256(key)``; distinct keys give independent streams.
    """
    digest = hashlib.sha256(_check_key(key).encode("utf-8")).digest()
    words = tuple(int.from_bytes(digest[i : i + 4], "little") for i in range(0, 32, 4))
    return np.random.SeedSequence(entropy=_check_seed(root_seed), spawn_key=words)


def _fn_name(fn: Callable[..., Any]) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def task_hash(fn: Callable[..., Any], key: str, payload: Any, root_seed: int) -> str:
    """Hash that names a task's stored result: function, key, payload and root seed."""
    return stable_hash(
        {"fn": _fn_name(fn), "key": _check_key(key), "payload": payload,
         "root_seed": _check_seed(root_seed)}
    )


# ----------------------------------------------------------------------------- tasks, store


@dataclass(frozen=True)
class Task:
    """One unit of a sweep.

    Attributes
    ----------
    key : str
        Unique, stable identity (e.g. ``"fdlc2_goal20/admittance/flat/0007"``): seeds the
        task and, with the payload, names its stored result.
    payload : Any
        Picklable input passed to the task function; must be hashable by
        :func:`stable_hash` (numbers, strings, arrays, dataclasses, mappings, sequences).
    """

    key: str
    payload: Any = None


class ResultStore:
    """Directory of finished task results, one atomic pickle per task hash.

    Parameters
    ----------
    root : path-like
        Directory (created on first write).
    """

    def __init__(self, root: str | os.PathLike[str]):
        self.root = Path(root)

    def path(self, digest: str) -> Path:
        return self.root / f"{digest}.pkl"

    def has(self, digest: str) -> bool:
        return self.path(digest).is_file()

    def load(self, digest: str) -> Any:
        with open(self.path(digest), "rb") as fh:
            record = pickle.load(fh)
        return record["result"]

    def save(self, digest: str, key: str, result: Any) -> Path:
        data = pickle.dumps({"key": key, "result": result}, protocol=pickle.HIGHEST_PROTOCOL)
        return atomic_write_bytes(self.path(digest), data)

    def __len__(self) -> int:
        return len(list(self.root.glob("*.pkl"))) if self.root.is_dir() else 0


# ----------------------------------------------------------------------------- executors


def _invoke(fn: TaskFn, payload: Any, seed: np.random.SeedSequence) -> Any:
    return fn(payload, seed)


Job = tuple[str, Any, np.random.SeedSequence]  # (key, payload, seed)


class Executor:
    """Runs task functions; subclasses implement :meth:`run`.

    Executors are context managers: ``with make_executor("local", 2) as ex: ...`` releases
    worker processes or the Dask client on exit.
    """

    name = "executor"

    def run(self, fn: TaskFn, jobs: Sequence[Job]) -> Iterator[tuple[str, Any]]:
        """Yield ``(key, result)`` as tasks finish (any order).

        On the first failing task, no new tasks are started, tasks already finished are
        still yielded, and :class:`TaskError` is raised at the end.
        """
        raise NotImplementedError

    def close(self) -> None:
        """Release resources (idempotent)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class LocalExecutor(Executor):
    """Local worker processes, or in-process serial execution when ``workers == 1``.

    Parameters
    ----------
    workers : int or None
        Number of worker processes; ``None`` means ``os.cpu_count()``. ``1`` runs tasks in
        the calling process, in order.
    mp_context : str
        ``multiprocessing`` start method for the pool (``"spawn"`` by default: safe with
        threads and native libraries such as MuJoCo).
    """

    name = "local"

    def __init__(self, workers: int | None = None, mp_context: str = "spawn"):
        if workers is None:
            workers = os.cpu_count() or 1
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise InvalidInputError("workers", f"must be a positive integer, got {workers!r}")
        self.workers = workers
        self.mp_context = mp_context
        self._pool: Any = None

    def _get_pool(self) -> Any:
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            ctx = multiprocessing.get_context(self.mp_context)
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)
        return self._pool

    def run(self, fn: TaskFn, jobs: Sequence[Job]) -> Iterator[tuple[str, Any]]:
        if self.workers == 1:
            for key, payload, seed in jobs:
                try:
                    result = fn(payload, seed)
                except Exception as exc:
                    raise TaskError(key, exc) from exc
                yield key, result
            return
        from concurrent.futures import FIRST_COMPLETED, wait

        pool = self._get_pool()
        futures = {pool.submit(_invoke, fn, payload, seed): key for key, payload, seed in jobs}
        failure: TaskError | None = None
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    if fut.cancelled():
                        continue
                    exc = fut.exception()
                    if exc is not None:
                        if failure is None:
                            failure = TaskError(futures[fut], exc)
                            failure.__cause__ = exc
                            for other in pending:
                                other.cancel()
                        continue
                    yield futures[fut], fut.result()
        finally:
            for fut in pending:
                fut.cancel()
        if failure is not None:
            raise failure

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers})"


class DaskExecutor(Executor):
    """Tasks on a Dask distributed cluster.

    Parameters
    ----------
    address : str or None
        Scheduler address (``"tcp://HOST:PORT"``); ``None`` starts a ``LocalCluster``.
    workers : int or None
        Workers of the local cluster (ignored with an address); ``None`` means
        ``os.cpu_count()``.
    processes : bool
        Local cluster with worker processes (``True``) or threads in this process.

    Notes
    -----
    Results are returned to the client and stored by :func:`run_tasks` on the client's
    file system, so workers need no shared directory. Workers must be able to import the
    task function (install ``bilevel`` on them).
    """

    name = "dask"

    def __init__(
        self, address: str | None = None, workers: int | None = None, processes: bool = True
    ):
        if address is not None and (not isinstance(address, str) or not address):
            raise InvalidInputError("address", f"must be 'tcp://HOST:PORT', got {address!r}")
        if workers is not None and (
            isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
        ):
            raise InvalidInputError("workers", f"must be a positive integer, got {workers!r}")
        self.address = address
        self.workers = workers
        self.processes = processes
        self._client: Any = None
        self._cluster: Any = None

    def _get_client(self) -> Any:
        if self._client is None:
            distributed = require("distributed", "dask", "the Dask executor")
            if self.address is None:
                self._cluster = distributed.LocalCluster(
                    n_workers=self.workers or os.cpu_count() or 1,
                    threads_per_worker=1,
                    processes=self.processes,
                    dashboard_address=None,
                    silence_logs=40,
                )
                self._client = distributed.Client(self._cluster)
            else:
                self._client = distributed.Client(self.address)
        return self._client

    def run(self, fn: TaskFn, jobs: Sequence[Job]) -> Iterator[tuple[str, Any]]:
        distributed = require("distributed", "dask", "the Dask executor")
        client = self._get_client()
        futures = {}
        for key, payload, seed in jobs:
            fut = client.submit(_invoke, fn, payload, seed, pure=False)
            futures[fut.key] = (key, fut)
        failure: TaskError | None = None
        try:
            for fut in distributed.as_completed([f for _, f in futures.values()]):
                key = futures[fut.key][0]
                if fut.status == "error":
                    if failure is None:
                        exc = fut.exception()
                        failure = TaskError(key, exc)
                        failure.__cause__ = exc
                        client.cancel([f for _, f in futures.values() if not f.done()])
                    continue
                if fut.status == "cancelled":
                    continue
                yield key, fut.result()
        finally:
            client.cancel([f for _, f in futures.values() if not f.done()])
        if failure is not None:
            raise failure

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def __repr__(self) -> str:
        where = self.address or f"LocalCluster(workers={self.workers})"
        return f"DaskExecutor({where})"


def make_executor(
    name: str = "local",
    workers: int | None = None,
    address: str | None = None,
    processes: bool = True,
) -> Executor:
    """Executor by name.

    Parameters
    ----------
    name : {"local", "dask"}
        ``"local"``: :class:`LocalExecutor`; ``"dask"``: :class:`DaskExecutor` (an
        ``address`` connects to a running scheduler, otherwise a local cluster starts).
    workers : int or None
        Worker count (``None``: CPU count).
    address : str or None
        Dask scheduler address; only valid with ``name="dask"``.
    processes : bool
        Dask local cluster with processes (default) or threads.
    """
    if name == "local":
        if address is not None:
            raise InvalidInputError(
                "address", "is only used with executor 'dask' (got executor 'local')"
            )
        return LocalExecutor(workers)
    if name == "dask":
        return DaskExecutor(address=address, workers=workers, processes=processes)
    raise InvalidInputError(
        "executor", f"unknown executor {name!r}; allowed: {', '.join(EXECUTORS)}"
    )


# ----------------------------------------------------------------------------- driver


def run_tasks(
    fn: TaskFn,
    tasks: Iterable[Task],
    *,
    executor: Executor | None = None,
    root_seed: int = 0,
    store: ResultStore | str | os.PathLike[str] | None = None,
    resume: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> list[Any]:
    """Run ``fn(task.payload, seed)`` for every task and return the results in task order.

    Parameters
    ----------
    fn : callable
        Module-level (picklable) function ``fn(payload, seed) -> result``; ``seed`` is the
        task's :func:`task_seed`. The result must be picklable.
    tasks : iterable of Task
        Tasks with unique keys.
    executor : Executor or None
        Where to run; ``None`` runs serially in this process.
    root_seed : int
        Root of every task's seed sequence.
    store : ResultStore, path or None
        Where finished results are kept for resume; ``None`` keeps nothing.
    resume : bool
        Load results already in ``store`` instead of recomputing them (``False``
        recomputes everything and overwrites the stored results).
    progress : callable or None
        Called as ``progress(done, total)`` after each task is available.

    Returns
    -------
    list
        ``[result of tasks[0], result of tasks[1], ...]``.

    Raises
    ------
    TaskError
        A task raised; results of tasks that finished before are stored first, so a rerun
        resumes from them.
    InvalidInputError
        Duplicate or empty task keys, bad seed.
    """
    tasks = list(tasks)
    root_seed = _check_seed(root_seed)
    seen: set[str] = set()
    for t in tasks:
        if not isinstance(t, Task):
            raise InvalidInputError("tasks", f"expected Task objects, got {type(t).__name__}")
        _check_key(t.key)
        if t.key in seen:
            raise InvalidInputError("task.key", f"duplicate task key {t.key!r}")
        seen.add(t.key)
    if store is not None and not isinstance(store, ResultStore):
        store = ResultStore(store)

    total = len(tasks)
    results: dict[str, Any] = {}
    digests = {t.key: task_hash(fn, t.key, t.payload, root_seed) for t in tasks}
    if store is not None and resume:
        for t in tasks:
            digest = digests[t.key]
            if store.has(digest):
                try:
                    results[t.key] = store.load(digest)
                except Exception:  # noqa: BLE001 - unreadable (a corrupt pickle raises
                    continue  # anything from ValueError to MemoryError): recompute
    if progress is not None and results:
        progress(len(results), total)

    jobs = [(t.key, t.payload, task_seed(root_seed, t.key)) for t in tasks if t.key not in results]
    if jobs:
        own = executor is None
        ex = executor if executor is not None else LocalExecutor(workers=1)
        try:
            for key, result in ex.run(fn, jobs):
                if store is not None:
                    store.save(digests[key], key, result)
                results[key] = result
                if progress is not None:
                    progress(len(results), total)
        finally:
            if own:
                ex.close()
    return [results[t.key] for t in tasks]
