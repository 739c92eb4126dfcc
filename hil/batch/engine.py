"""The one way the project runs many independent jobs: :class:`Engine`, a Dask ``LocalCluster`` of processes
with one thread each (or an existing cluster by its scheduler address), with :class:`hil.batch.worker.PrepareWorker`
building the FMU and designing the gains once per worker. Sweeps (:mod:`hil.batch.sweep`) and the paper
reproduction (``hil.paper.reproduce``) run on it."""
from __future__ import annotations

import logging
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Generator, Iterable, Iterator, Mapping, Sequence

from distributed import Client, LocalCluster, as_completed
from distributed.security import Security

from hil.batch.worker import PrepareWorker
from hil.errors import ConfigError


@dataclass(frozen=True)
class TlsFiles:
    """The files of a ``tls://`` scheduler's client: the CA that signed the cluster's certificates, and this
    client's certificate and private key (PEM), as Dask's ``Security`` takes them."""

    ca: Path
    cert: Path
    key: Path

    def check(self) -> None:
        """Refuse, before anything runs, a file that is missing or unreadable, and a private key that group or
        others may read (naming the option and the file)."""
        for option, path in (("--tls-ca", self.ca), ("--tls-cert", self.cert), ("--tls-key", self.key)):
            try:
                st = os.stat(path)
                with open(path, "rb") as f:
                    head = f.read(64)
            except OSError as exc:
                raise ConfigError(f"{option} {str(path)!r}: {exc.strerror}") from None
            if b"-----BEGIN" not in head:
                raise ConfigError(f"{option} {str(path)!r} is not a PEM file")
            if option == "--tls-key" and st.st_mode & 0o077:
                raise ConfigError(f"{option} {str(path)!r} is open to group or others (mode "
                                  f"{stat.S_IMODE(st.st_mode):04o}): a private key must be readable by its owner "
                                  f"only (chmod 600)")

    def security(self) -> Security:
        return Security(tls_ca_file=str(self.ca), tls_client_cert=str(self.cert), tls_client_key=str(self.key),
                        require_encryption=True)


def check_options(scheduler: str | None, workers: int | None, tls: TlsFiles | None) -> None:
    """Refuse, naming the option, a combination of cluster options that cannot work (before anything runs)."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if scheduler is not None and workers is not None:
        raise ConfigError("--workers starts a local cluster; with --scheduler the cluster has its own workers")
    is_tls = scheduler is not None and scheduler.startswith("tls://")
    if is_tls and tls is None:
        raise ConfigError(f"--scheduler {scheduler}: a tls:// scheduler needs --tls-ca, --tls-cert and --tls-key")
    if tls is not None and not is_tls:
        raise ConfigError(f"--tls-ca, --tls-cert and --tls-key are for a tls:// scheduler, not "
                          f"{scheduler or 'the local cluster'}")
    if tls is not None:
        tls.check()


class Engine:
    """A Dask client on a LocalCluster of processes (one thread each) or on an existing cluster.

    Parameters
    ----------
    scheduler : address of an existing scheduler (``tls://host:8786``, or ``tcp://`` on a trusted network);
        None starts a LocalCluster.
    workers : processes of the LocalCluster (default: one per core).
    tls : the client's certificate files, needed by a ``tls://`` scheduler and only by one.
    plants : plant parameter sets whose gains each worker designs once (``{}`` = the default plant).
    """

    def __init__(self, *, scheduler: str | None = None, workers: int | None = None,
                 plants: Sequence[Mapping[str, float]] = ({},), tls: TlsFiles | None = None) -> None:
        check_options(scheduler, workers, tls)
        self.scheduler, self.tls = scheduler, tls
        self.workers = workers or default_workers()
        self.plants = plants
        self.cluster: LocalCluster | None = None
        self.client: Client | None = None

    def __enter__(self) -> "Engine":
        # the workers inherit this process's environment (the FMU and design cache folder among it)
        try:
            if self.scheduler is None:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            # no dashboard; its HTTP server (health checks) on a free
                                            # local port, not on 8787, which a real cluster may hold
                                            dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                                            silence_logs=logging.ERROR)
                self.client = Client(self.cluster)
            else:
                kw = {"security": self.tls.security()} if self.tls is not None else {}
                self.client = Client(self.scheduler, timeout=10, **kw)
        except (OSError, ValueError) as exc:  # ValueError: a certificate or key that does not load
            self.close()
            raise ConfigError(f"--scheduler {self.scheduler}: cannot connect: {exc}") from None
        self.client.register_plugin(PrepareWorker(self.plants))
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    @property
    def n_workers(self) -> int:
        assert self.client is not None
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def map_unordered(self, fn: Callable, items: Iterable[Any], *, keys: Iterable[str] | None = None,
                      return_exceptions: bool = False) -> Iterator[tuple[Any, Any]]:
        """Run ``fn(item)`` for every item on the cluster; yields ``(item, result)`` as they finish.

        With ``return_exceptions`` a task that fails (such as one that killed every worker it was given:
        Dask's KilledWorker) yields its exception as the result instead of raising it.
        """
        assert self.client is not None
        items = list(items)
        keys = list(keys) if keys is not None else [None] * len(items)
        futures = {self.client.submit(fn, item, key=key, pure=False) if key else
                   self.client.submit(fn, item, pure=False): item for item, key in zip(items, keys)}
        for fut in as_completed(futures):
            item = futures.pop(fut)
            try:
                result = fut.result()
            except Exception as exc:
                if not return_exceptions:
                    raise
                result = exc
            fut.release()
            yield item, result

    def drive(self, jobs: Sequence[Generator[tuple, Any, Any]]) -> Iterator[tuple[int, Any]]:
        """Run jobs that each ask for one task at a time: a job yields ``(fn, *args)``, receives its result and
        yields the next, until it returns its value. Yields ``(job index, value)`` as jobs finish; the tasks of
        all jobs share the cluster (a bisection is such a job; a single task is a job of one step)."""
        assert self.client is not None
        pending = as_completed()
        owner = {}

        def submit(i: int, task: tuple) -> None:
            fut = self.client.submit(task[0], *task[1:], pure=False)
            owner[fut.key] = i
            pending.add(fut)

        for i, job in enumerate(jobs):
            submit(i, next(job))
        for fut in pending:
            i = owner.pop(fut.key)
            result = fut.result()
            fut.release()
            try:
                submit(i, jobs[i].send(result))
            except StopIteration as stop:
                yield i, stop.value


def task(fn: Callable, *args: Any) -> Generator[tuple, Any, Any]:
    """A job of :meth:`Engine.drive` that runs one task and returns its result."""
    return (yield (fn, *args))


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        return os.cpu_count() or 1
