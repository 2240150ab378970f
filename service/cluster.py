"""The service's Dask link: held by the app's lifespan when ``dask_scheduler`` is set.

For ``local:N`` it starts the cluster (N worker processes) with the service, since the service's
own workers are daemonic processes that may not start children; every job's pipeline then
connects to the scheduler's address (:mod:`sparsebtf.cluster` does the work, so a job on the
cluster is checkpointed, cancelled and reported as a local one). The asynchronous client kept
here watches the cluster for ``/healthz``. Job state stays in SQLite: the scheduler keeps none.
"""

from __future__ import annotations

import asyncio
import logging

from sparsebtf.spec import check_scheduler

log = logging.getLogger("sparsebtf.cluster")


class ClusterLink:
    """The cluster of ``scheduler``: :meth:`start` gives the address the jobs use."""

    def __init__(self, scheduler: str):
        self.scheduler, self.address = scheduler, scheduler
        self._cluster = self.client = None

    async def start(self) -> str:
        from distributed import Client, LocalCluster

        from sparsebtf.cluster import HANDSHAKE_PAUSES, LOCAL_HTTP

        local = check_scheduler(self.scheduler)
        if local is not None:
            self._cluster = await LocalCluster(
                n_workers=local,
                threads_per_worker=1,
                processes=True,
                dashboard_address=LOCAL_HTTP,
                worker_dashboard_address=LOCAL_HTTP,
                asynchronous=True,
            )
            self.address = self._cluster.scheduler_address
        log.info("jobs run on the Dask scheduler at %s", self.address)
        pauses = iter(HANDSHAKE_PAUSES)
        while self.client is None:
            client = Client(self.address, asynchronous=True, timeout=10, set_as_default=False)
            try:
                self.client = await client
            except AssertionError:  # another client's message crossed the handshake
                await client.close()
                pause = next(pauses, None)
                if pause is None:
                    log.warning("Dask scheduler %s: handshake crossed by other messages", self.address)
                    break
                await asyncio.sleep(pause)
            except (OSError, TimeoutError) as err:  # jobs will fail by name until it is back
                log.warning("Dask scheduler %s unreachable at start-up: %s", self.address, err)
                break
        return self.address

    def info(self) -> dict:
        """How many workers the cluster has now (None while the scheduler is unreachable); not its
        address, which ``/healthz`` would show to anyone."""
        workers = None
        if self.client is not None and self.client.status == "running":
            workers = len(self.client.scheduler_info(n_workers=-1).get("workers", {}))
        return {"executor": "dask", "dask_workers": workers}

    async def stop(self) -> None:
        if self.client is not None:
            await self.client.close()
        if self._cluster is not None:
            await self._cluster.close()
