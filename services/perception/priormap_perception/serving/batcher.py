"""Dynamic batching: concurrent frames wait up to a bound for each other, then run as one forward pass."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")


@dataclass
class _Pending(Generic[Item, Result]):
    item: Item
    future: asyncio.Future[Result]
    enqueued_s: float = field(default_factory=time.perf_counter)
    waited_s: float = 0.0


class DynamicBatcher(Generic[Item, Result]):
    """Collects items into batches of at most `max_batch`, waiting at most `timeout_s` after the first.

    `run_batch` is called in a worker thread, one batch at a time, and returns one result per item; an
    exception fails every item of that batch (and only that batch).
    """

    def __init__(
        self,
        run_batch: Callable[[Sequence[Item]], Sequence[Result]],
        max_batch: int,
        timeout_s: float,
        on_batch: Callable[[int, float], None] | None = None,
    ) -> None:
        self.run_batch = run_batch
        self.max_batch = max_batch
        self.timeout_s = timeout_s
        self.on_batch = on_batch
        self._queue: asyncio.Queue[_Pending[Item, Result]] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        """Start the batching loop on the running event loop."""
        self._task = asyncio.get_running_loop().create_task(self._loop())

    async def stop(self) -> None:
        """Stop the loop; queued items fail with CancelledError."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        while not self._queue.empty():
            self._queue.get_nowait().future.cancel()

    async def submit(self, item: Item) -> tuple[Result, float]:
        """Queue one item; returns its result and the seconds it waited before its batch ran."""
        pending: _Pending[Item, Result] = _Pending(item, asyncio.get_running_loop().create_future())
        await self._queue.put(pending)
        result = await pending.future
        return result, pending.waited_s

    async def _loop(self) -> None:
        while True:
            first = await self._queue.get()
            batch = [first]
            deadline = time.perf_counter() + self.timeout_s
            while len(batch) < self.max_batch:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), remaining))
                except TimeoutError:
                    break
            batch = [p for p in batch if not p.future.cancelled()]
            if not batch:
                continue
            started = time.perf_counter()
            for p in batch:
                p.waited_s = started - p.enqueued_s
            try:
                results = await asyncio.to_thread(self.run_batch, [p.item for p in batch])
            except Exception as exc:  # the batch fails; the loop goes on
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(exc)
                continue
            if self.on_batch is not None:
                self.on_batch(len(batch), time.perf_counter() - started)
            for p, result in zip(batch, results, strict=True):
                if not p.future.done():
                    p.future.set_result(result)
