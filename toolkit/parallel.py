"""Running independent units of work — strips, tiles, chunks — in one process or on Dask.

Heavy stages are written as a pure function over one unit with plain, serialisable arguments
(paths, numbers, small dataclasses); :class:`Executor` maps it over the units:

* ``scheduler=None`` / ``"auto"``: in-process when ``workers`` is 1, else an embedded
  ``distributed.LocalCluster`` of ``workers`` single-threaded processes;
* ``"sync"``: always in-process (debugging, tests);
* ``"local"``: an embedded LocalCluster;
* an address (``tcp://host:8786`` or ``host:8786``): an existing Dask cluster.

Results come back in the order of the inputs, so a stage gives the same output however many
workers run it. Tasks should write their own outputs and return small summaries: nothing
gathers all points on one worker.

``with executor:`` nests: an embedded cluster starts at the first ``with`` (or, for a ``lazy``
executor, at the first :meth:`Executor.map` inside it) and lives until the outermost ``with``
ends, so stages that each open the executor they are given share one cluster and its warm
workers (imports, compiled kernels, caches). ``lt-pipeline`` runs all its stages on one lazy
executor: a rerun whose stages are all up to date starts no cluster at all. Without any ``with``,
each :meth:`Executor.map` call starts and stops a cluster of its own.

>>> with Executor("sync") as ex:
...     ex.map(abs, [-1, 2, -3])
[1, 2, 3]
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Callable, Iterable, Sequence

from .errors import InputError
from .progress import progress, verbosity


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


class Executor:
    """Maps a function over independent work items (see module docstring)."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None, memory_limit: str = "auto",
                 lazy: bool = False, lifetime: str = "this stage"):
        self.scheduler = (scheduler or "auto").strip()
        self.workers = int(workers) if workers else None
        self.memory_limit = memory_limit
        # lazy: entering does not start the cluster, the first map does (and it stays until the
        # outermost exit); lifetime: what the dashboard line says the cluster lives for.
        self.lazy = lazy
        self.lifetime = lifetime
        self._client = None
        self._cluster = None
        self._depth = 0

    @property
    def mode(self) -> str:
        if self.scheduler == "sync":
            return "sync"
        if self.scheduler == "auto":
            return "sync" if (self.workers or 1) <= 1 else "local"
        if self.scheduler == "local":
            return "local"
        return "remote"

    def __enter__(self) -> "Executor":
        self._depth += 1
        if self.mode == "sync" or self._client is not None or (self.lazy and self._depth == 1):
            return self
        try:
            self._start()
        except BaseException:
            self._depth -= 1
            raise
        return self

    def _start(self) -> None:
        mode = self.mode
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - dask is a dependency
            raise InputError("--scheduler", "dask.distributed is not installed", "pip install 'dask[distributed]'") from None
        # distributed logs every worker start and a heartbeat traceback on shutdown; users see
        # them only when debugging (-vv).
        logging.getLogger("distributed").setLevel(logging.INFO if verbosity() >= 2 else logging.CRITICAL)
        if mode == "local":
            n = self.workers or default_workers()
            # Workers are single-threaded processes, and Dask sets OMP/MKL threads to 1 in them;
            # numba's parallel kernels would still start one thread per core in every worker
            # (workers x cores threads): give each worker its share of the cores instead.
            numba_threads = str(max(1, default_workers() // n))
            self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                         memory_limit=self.memory_limit, dashboard_address=":0",
                                         silence_logs=40, env={"NUMBA_NUM_THREADS": numba_threads})
            self._client = Client(self._cluster)
        else:
            address = self.scheduler if "://" in self.scheduler else f"tcp://{self.scheduler}"
            try:
                self._client = Client(address, timeout="10s")
            except ValueError as exc:       # distributed's parse of a malformed address
                raise InputError("--scheduler", f"{self.scheduler!r} is not auto, sync, local or a scheduler address ({exc})",
                                 "give auto, sync, local or host:port of a running Dask scheduler") from None
            except (OSError, TimeoutError) as exc:
                raise InputError("--scheduler", f"cannot reach the Dask scheduler at {address} ({exc})",
                                 "start it (dask scheduler) or check the address") from None
        link = getattr(self._client, "dashboard_link", None)
        if link and verbosity() >= 1:
            # Only with -v: the embedded cluster (and its dashboard) ends with the outermost `with`.
            print(f"Dask dashboard: {link} (while {self.lifetime} runs)", file=sys.stderr)

    def __exit__(self, *exc) -> None:
        self._depth = max(0, self._depth - 1)
        if self._depth == 0:
            self.close()

    def close(self) -> None:
        """Stop the embedded cluster (or disconnect) now, however deeply the executor is entered."""
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    @property
    def client(self):
        """The ``distributed.Client`` while a cluster is open (None in-process)."""
        return self._client

    @property
    def dashboard_link(self) -> str | None:
        return getattr(self._client, "dashboard_link", None) if self._client else None

    def map(self, func: Callable, items: Iterable, desc: str = "", unit: str = "task", **kwargs) -> list:
        """``[func(item, **kwargs) for item in items]``, possibly on Dask, in input order."""
        items = list(items)
        if self._client is None:
            if self.mode != "sync" and self._depth > 0:      # a lazy executor's first map
                self._start()
            elif self.mode != "sync":
                with self:
                    return self.map(func, items, desc, unit, **kwargs)
        if self._client is None:
            return [func(item, **kwargs) for item in progress(items, desc=desc, unit=unit)]
        from distributed import as_completed

        futures = self._client.map(func, items, pure=False, **kwargs)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list = [None] * len(items)
        bar = progress(total=len(items), desc=desc, unit=unit)
        try:
            for fut in as_completed(futures):
                results[index[fut.key]] = fut.result()  # re-raises the task's own exception
                bar.update(1)
        finally:
            bar.close()
            for f in futures:
                f.release()
        return results


def executor_from_args(args) -> Executor:
    """An :class:`Executor` from a tool's ``--scheduler`` / ``--workers`` options."""
    return Executor(getattr(args, "scheduler", None), getattr(args, "workers", None))
