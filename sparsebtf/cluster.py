"""Scale-out on Dask distributed: encode batches and training sums as tasks on a cluster.

A job's ``scheduler`` picks the executor: none runs everything in this process (the default);
``tcp://HOST:PORT`` (or ``tls://``) connects to a running Dask scheduler; ``local:N`` starts a
:class:`~distributed.LocalCluster` of N worker processes for the run. Only the pure per-batch
work travels: :func:`sparsebtf.compress.encode_part` and :func:`sparsebtf.train.batch_sums`.
This process keeps everything stateful - checkpoints, the order of results, the global
allocation, the dictionary updates and the archive - so the output is byte-identical to a local
run whatever the number of workers and the order tasks finish in, and a worker lost mid-job
only costs its tasks, which Dask runs again elsewhere.

A task reads its batch from the working store itself when every worker sees the store's files at
the same path (a shared filesystem; checked at the start of each pass), else the batch's bytes
travel with the task. Each worker builds its backend once per thread (:class:`BackendPlugin`:
an OpenCL context does not pickle).
"""

from __future__ import annotations

import concurrent.futures
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from distributed import Client, LocalCluster, WorkerPlugin, as_completed, get_worker

from .errors import ClusterError
from .spec import check_scheduler

PLUGIN = "sparsebtf-backends"
CONNECT_SECONDS = 20.0  # how long connecting to a scheduler may take before the job fails
#: Pauses (s) between tries of a client's handshake. distributed's Client asserts that the
#: scheduler's first message batch holds only its stream-start; a broadcast sent in the same 2 ms
#: (another client's cancelled keys, say) breaks that assertion, so a crossed handshake is retried.
HANDSHAKE_PAUSES = (0.05, 0.1, 0.2, 0.4, 0.8)
#: Where a cluster this process starts serves its scheduler's HTTP routes. Dask always starts that
#: server, on every interface at port 8787 by default: a free port on the loopback neither shows
#: the scheduler to the network nor warns when another Dask already holds 8787.
LOCAL_HTTP = "127.0.0.1:0"


def connect(scheduler: str) -> Client:
    """A client of the scheduler at ``scheduler``, its handshake retried when another client's
    message crossed it (see :data:`HANDSHAKE_PAUSES`).

    >>> with LocalCluster(n_workers=1, processes=False, dashboard_address=LOCAL_HTTP) as lc:
    ...     with connect(lc.scheduler_address) as client:
    ...         len(client.scheduler_info()["workers"])
    1
    """
    pauses = iter(HANDSHAKE_PAUSES)
    while True:
        try:
            return _Client(scheduler, timeout=CONNECT_SECONDS, set_as_default=False)
        except AssertionError:
            pause = next(pauses, None)
            if pause is None:
                raise ConnectionError(
                    f"its handshake was crossed by other messages {len(HANDSHAKE_PAUSES) + 1} times"
                ) from None
            time.sleep(pause)


class _Client(Client):
    """distributed's Client, closed when its handshake fails: its constructor would leave it half
    open (its loop thread running, its comm to the scheduler held) with nothing to close it by."""

    def start(self, **kwargs) -> None:
        try:
            super().start(**kwargs)
        except AssertionError:
            self.close(timeout=CONNECT_SECONDS)
            raise


class BackendPlugin(WorkerPlugin):
    """Builds each named backend once per worker thread, on first use.

    >>> plugin = BackendPlugin()
    >>> plugin.setup(worker=None)
    >>> plugin.get("numpy") is plugin.get("numpy"), plugin.get("numpy").name
    (True, 'numpy')
    """

    name = PLUGIN

    def setup(self, worker) -> None:
        self._local = threading.local()

    def get(self, name: str):
        from .backends import get_backend

        cache = self._local.__dict__.setdefault("backends", {})
        if name not in cache:
            cache[name] = get_backend(name)
        return cache[name]


def _backend(name: str):
    return get_worker().plugins[PLUGIN].get(name)


def _fingerprint(path: Path) -> tuple[int, bytes, bytes]:
    """What identifies a file across machines: its size, first and last 64 KiB."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(65536)
        f.seek(max(0, size - 65536))
        return size, head, f.read(65536)


def _sees(path: str, fingerprint: tuple[int, bytes, bytes]) -> bool:
    """On a worker: is the file at ``path`` the client's file?"""
    try:
        return _fingerprint(Path(path)) == fingerprint
    except OSError:
        return False


def _timed(fn, *args) -> tuple:
    t0 = time.perf_counter()
    be = _backend(args[-1])
    before = dict(be.fallbacks)
    out = fn(*args[:-1], be)
    fallbacks = {op: n - before.get(op, 0) for op, n in be.fallbacks.items() if n - before.get(op, 0)}
    return out, fallbacks, time.perf_counter() - t0


def _encode_task(source, first: int, count: int, common: tuple, backend: str) -> tuple:
    from .angular_base import ResidualStore
    from .compress import channels_of, encode_part
    from .store import BTFStore

    ens, params, norm, domain, base = common

    def work(be):
        if isinstance(source, str):  # the store, less its shared base where it has one
            with BTFStore(source) if base is None else ResidualStore(source, base) as st:
                block = st.read_patches(first, count)
        else:
            block = source
        return encode_part(channels_of(block, norm, domain), ens, params, be)

    return _timed(work, backend)


def _train_task(source, first: int, count: int, common: tuple, backend: str) -> tuple:
    from .train import batch_sums
    from .trainset import PointFile

    ens, tau, beta = common

    def work(be):
        if isinstance(source, str):
            pts = PointFile(source)
            try:
                x = pts.read(first, count)
            finally:
                pts.close()
        else:
            x = source
        return batch_sums(x, ens, tau, beta, be)

    return _timed(work, backend)


class DaskExecutor:
    """Runs a job's per-batch work on a Dask cluster; a context manager that closes its client
    (and the cluster it started, for ``local:N``).

    >>> with DaskExecutor("local:1") as ex:
    ...     ex.info()["workers"]
    1
    """

    def __init__(self, scheduler: str):
        # A lost scheduler is reported once, as a ClusterError, not as distributed's tracebacks:
        # its whole logger tree is quiet (distributed.batched, say, logs the closed comm it was
        # writing to), and those of its loggers that its configuration gives a level of their own.
        for name in ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]:
            logging.getLogger(name).setLevel(logging.CRITICAL + 1)
        local = check_scheduler(scheduler)
        self.scheduler, self._cluster = scheduler, None
        try:
            if local is not None:
                self._cluster = LocalCluster(
                    n_workers=local,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=LOCAL_HTTP,
                    worker_dashboard_address=LOCAL_HTTP,
                )
                self.client = Client(self._cluster, set_as_default=False)
            else:
                self.client = connect(scheduler)
        except (OSError, TimeoutError) as err:
            self.close()
            raise ClusterError(f"scheduler {scheduler}: cannot connect ({err})") from None
        self.client.register_plugin(BackendPlugin(), name=PLUGIN)
        self.stats = {"tasks": 0, "bytes_sent": 0, "bytes_received": 0, "task_seconds": 0.0, "shared": None}

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self._cluster is not None:
            self._cluster.close()

    def info(self) -> dict:
        """The scheduler, its workers and threads, and what the tasks so far moved."""
        workers = self.client.scheduler_info(n_workers=-1)["workers"].values()
        return {
            "executor": "dask",
            "scheduler": self.scheduler,
            "workers": len(workers),
            "threads": sum(w["nthreads"] for w in workers),
            **self.stats,
        }

    def _shared(self, path: Path) -> bool:
        """Does every worker see ``path`` as this process does?"""
        fp = _fingerprint(path)
        try:
            seen = self.client.run(_sees, str(path), fp)
        except (OSError, TimeoutError) as err:
            raise self._lost(err) from None
        self.stats["shared"] = bool(seen) and all(seen.values())
        return self.stats["shared"]

    def _lost(self, err: BaseException) -> ClusterError:
        return ClusterError(
            f"scheduler {self.scheduler} was lost while the job ran ({type(err).__name__}); the batches "
            "already finished stay in the job's checkpoint, and running the job again resumes from them"
        )

    def _run(self, fn, firsts: list[int], payload, common: tuple, backend: str) -> Iterator[tuple[int, object, dict]]:
        """(first, result, fallbacks) of ``fn`` for every batch, in batch order; at most twice
        the cluster's threads of tasks in flight, so neither side holds more than that many
        batches. A close of the generator (a cancel) cancels what is still queued."""
        if not firsts:
            return
        (common,) = self.client.scatter([common], broadcast=True, hash=False)
        window = 2 * max(1, self.info()["threads"])
        queue, futures, results = list(firsts), {}, {}
        done = as_completed(loop=self.client.loop)  # not the default client's: that may be another one

        def submit() -> None:
            first = queue.pop(0)
            src, count = payload(first)
            if not isinstance(src, str):  # the batch goes to a worker first, not into the task graph
                self.stats["bytes_sent"] += src.nbytes
                (src,) = self.client.scatter([src], hash=False)
            fut = self.client.submit(fn, src, first, count, common, backend, pure=False)
            futures[fut.key] = (fut, first)
            done.add(fut)

        try:
            while queue and len(futures) < window:
                submit()
            for expected in firsts:
                while expected not in results:
                    fut = next(done)
                    try:
                        out, fallbacks, seconds = fut.result()
                    except (concurrent.futures.CancelledError, OSError, TimeoutError) as err:
                        raise self._lost(err) from None
                    _, first = futures.pop(fut.key)
                    fut.release()
                    self.stats["tasks"] += 1
                    self.stats["task_seconds"] += seconds
                    self.stats["bytes_received"] += _nbytes(out)
                    results[first] = (out, fallbacks)
                    if queue:
                        submit()
                out, fallbacks = results.pop(expected)
                yield expected, out, fallbacks
        finally:
            if futures and self.client.status == "running":
                self.client.cancel([f for f, _ in futures.values()])
            common.release()

    def encode(self, store, pending: list[int], batch: int, ensembles, params, norm, domain, backend):
        """(first, part) of every pending encode batch, in order (see :func:`sparsebtf.compress.encode_store`)."""
        shared = self._shared(store.path / "data.npy")

        def payload(first: int):
            count = min(batch, store.n_patches - first)
            return (str(store.path) if shared else store.read_patches(first, count)), count

        for first, part, fallbacks in self._run(
            _encode_task,
            pending,
            payload,
            (ensembles, params, norm, domain, getattr(store, "base", None)),
            backend.name,
        ):
            for op, n in fallbacks.items():
                backend.fallbacks[op] += n
            yield first, part

    def train_sums(self, points, firsts: list[int], batch: int, ens, tau: int, beta: float, backend: str):
        """(first, errors, sums) of every training batch, in order (see :func:`sparsebtf.train.batch_sums`)."""
        path = getattr(points, "path", None)  # a PointFile; points in memory always travel
        shared = path is not None and self._shared(path)
        self.stats["shared"] = shared

        def payload(first: int):
            return (str(path) if shared else points.read(first, batch)), batch

        for first, (e, g), _ in self._run(_train_task, firsts, payload, (ens, tau, beta), backend):
            yield first, e, g


def _nbytes(obj) -> int:
    """Bytes of the arrays in a task's result."""
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(v) for v in obj)
    return 0
