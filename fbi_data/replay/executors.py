"""Where replay's episodes run: in this process, a local process pool, or a Ray cluster.

Replay asks one small interface, :class:`EpisodeExecutor`: ``map(items)`` runs a task on each item
(a batch of ``(index, episode name)`` pairs: consecutive episodes replayed together, see
``ReplayConfig.batch_frames``) and yields the results in the items' order as they finish (a
finished episode waits only for those before it, which the store's commit order needs). Each
worker process builds its state once from the payload (replay's plan: meshes, layouts, kinematics)
with ``init(payload)``, then runs ``task(state, item)`` per item. The driver alone writes the store,
so the store's guarantees (commit protocol, ``--resume``) do not depend on the executor.

* :class:`InProcessExecutor`: one worker, this process.
* :class:`ProcessPoolEpisodeExecutor`: ``workers`` spawned processes on this host.
* :class:`RayEpisodeExecutor`: Ray tasks on a cluster (``pip install 'fbi-toolkit[ray]'``), each
  asking for one CPU, or one GPU on ``cuda``; a task whose worker dies is retried by Ray.
"""

from __future__ import annotations

import collections
import multiprocessing as mp
import pickle
import tempfile
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Protocol

import torch

from fbi_data.replay.config import EXECUTORS

#: times Ray runs a task again after its worker process (or node) died: a killed or preempted worker
#: costs a rerun of its episode, not the replay (an exception raised by the task is not retried)
RAY_TASK_RETRIES = 3
#: tasks kept in flight per slot of the cluster (CPU, or GPU with device cuda): every slot has its
#: next episode queued, and the driver holds at most this many unwritten episodes per slot
RAY_TASKS_PER_SLOT = 2


class WorkerLost(RuntimeError):
    """A worker process died (killed, out of memory) and its item was not recovered."""


class ExecutorUnavailable(RuntimeError):
    """The executor cannot run: its cluster cannot be joined, or it lacks the resources a task asks for."""


class EpisodeExecutor(Protocol):
    """Runs ``task(state, item)`` over items; see the module docstring."""

    def map(self, items: Sequence[Any]) -> Iterator[Any]:
        """The task's results for ``items``, in their order, each yielded as soon as it and those
        before it are done. Raises the task's exception, or :class:`WorkerLost`."""
        ...

    def close(self) -> None:
        """Stop the workers; no queued item starts after this."""
        ...


def _worker_setup() -> None:
    """Per worker process: one torch thread (a process per core; torch's intra-op threads only
    contend on replay's small tensors), and Warp quiet (no line per kernel module under a progress
    bar, no CUDA-driver notice per worker)."""
    from fbi_data.warp_setup import init_warp

    torch.set_num_threads(1)
    init_warp(quiet=True)


class InProcessExecutor:
    """One worker: this process (torch single-threaded meanwhile, as in the workers)."""

    def __init__(self, init: Callable[[Any], Any], task: Callable[[Any, Any], Any], payload: Any):
        self.init, self.task, self.payload = init, task, payload
        self.state = None

    def map(self, items: Sequence[Any]) -> Iterator[Any]:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            if self.state is None:
                self.state = self.init(self.payload)
            for item in items:
                yield self.task(self.state, item)
        finally:
            torch.set_num_threads(threads)

    def close(self) -> None:
        self.state = None


# --- local process pool --------------------------------------------------------------

_POOL_STATE: tuple[Callable, Any] | None = None  # (task, state) of this pool worker


def _pool_init(payload_file: str) -> None:
    global _POOL_STATE
    _worker_setup()
    with open(payload_file, "rb") as f:
        init, task, payload = pickle.load(f)
    _POOL_STATE = (task, init(payload))


def _pool_call(item: Any) -> Any:
    task, state = _POOL_STATE
    return task(state, item)


class ProcessPoolEpisodeExecutor:
    """``workers`` spawned processes (Warp and torch are not fork-safe) on this host."""

    def __init__(self, init: Callable[[Any], Any], task: Callable[[Any, Any], Any], payload: Any, workers: int):
        self._tmp = tempfile.TemporaryDirectory(prefix="fbi-replay-")
        # the payload (replay's plan, meshes and layouts: ~10 MB pickled) goes by file: passed inline, each
        # worker's start would block this process until that worker had imported torch and Warp, so the
        # workers would start one after another
        payload_file = Path(self._tmp.name) / "payload.pickle"
        payload_file.write_bytes(pickle.dumps((init, task, payload), protocol=pickle.HIGHEST_PROTOCOL))
        # an executor, not a Pool: a worker that dies (killed, out of memory) breaks it and raises here,
        # where a Pool would wait for its lost item forever
        self.pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_pool_init,
                                        initargs=(str(payload_file),))

    def map(self, items: Sequence[Any]) -> Iterator[Any]:
        try:
            yield from self.pool.map(_pool_call, items)
        except BrokenProcessPool:
            # the surviving workers would keep the executor (and this process) waiting on them
            for child in mp.active_children():
                child.terminate()
            raise WorkerLost("a replay worker process died (killed or out of memory)") from None

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)  # also on an error (a bad episode, Ctrl-C): no queued item starts
        self._tmp.cleanup()


# --- Ray -----------------------------------------------------------------------------

def import_ray():
    """The ``ray`` module, or one line naming the extra that installs it."""
    try:
        import ray
    except ModuleNotFoundError:
        raise ModuleNotFoundError("the Ray executor needs Ray: pip install 'fbi-toolkit[ray]' (or 'ray>=2.9')",
                                  name="ray") from None
    return ray


#: per Ray worker process: payload key -> state, so a worker builds its replayer once per run, not per task
_RAY_STATE: dict[str, Any] = {}


def _ray_call(key: str, payload_box: list, init: Callable, task: Callable, item: Any) -> Any:
    if key not in _RAY_STATE:
        import ray

        _worker_setup()
        _RAY_STATE.clear()  # a worker reused by a later run drops the earlier run's replayer
        # the payload's ObjectRef is boxed in a list so that Ray does not fetch it for every task; it is
        # pickled bytes, so that its arrays are this worker's own (writable), as in the process pool
        _RAY_STATE[key] = init(pickle.loads(ray.get(payload_box[0])))
    return task(_RAY_STATE[key], item)


class RayEpisodeExecutor:
    """Ray tasks on the cluster at ``address`` (None: the Ray this process already joined, else a new
    local one). ``num_gpus=1`` per task on ``cuda`` (Ray sets each task's visible GPU), one CPU otherwise.

    The payload is put in the object store once; at most :data:`RAY_TASKS_PER_SLOT` tasks per slot are
    in flight, so the driver's memory does not grow with the episode count.
    """

    def __init__(self, init: Callable[[Any], Any], task: Callable[[Any, Any], Any], payload: Any,
                 address: str | None = None, device: str = "cpu"):
        ray = self.ray = import_ray()
        self.pending: collections.deque = collections.deque()  # ObjectRefs of the tasks in flight, oldest first
        self.owns_ray = not ray.is_initialized()
        if self.owns_ray:
            import logging

            try:
                ray.init(address=address, logging_level=logging.WARNING, include_dashboard=False)
            except Exception as exc:  # Ray raises several types for an address it cannot join
                raise ExecutorUnavailable(f"cannot join the Ray cluster at {address}: {exc}") from None
        self.gpu = device.startswith("cuda")
        resource = "GPU" if self.gpu else "CPU"
        slots = int(ray.cluster_resources().get(resource, 0))
        if slots < 1:
            self.close()
            where = address or "this process"
            raise ExecutorUnavailable(f"the Ray cluster at {where} has no {resource} for replay's tasks "
                                      f"(its resources: {ray.cluster_resources()})")
        self.window = RAY_TASKS_PER_SLOT * slots
        options = {"num_gpus": 1, "num_cpus": 1} if self.gpu else {"num_cpus": 1}
        self.remote = ray.remote(max_retries=RAY_TASK_RETRIES, **options)(_ray_call)
        self.key = uuid.uuid4().hex
        self.payload_box = [ray.put(pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))]
        self.init, self.task = init, task

    def map(self, items: Sequence[Any]) -> Iterator[Any]:
        ray = self.ray
        todo = iter(items)
        for item in todo:  # fill the window
            self.pending.append(self.remote.remote(self.key, self.payload_box, self.init, self.task, item))
            if len(self.pending) >= self.window:
                break
        while self.pending:
            try:
                result = ray.get(self.pending[0])
            except ray.exceptions.RayTaskError as exc:  # the task's own exception (a bad episode)
                raise (exc.cause if isinstance(exc.cause, BaseException) else exc) from None
            except ray.exceptions.RayError as exc:  # its worker or node died, retries spent
                died = f"a Ray task's worker died {RAY_TASK_RETRIES + 1} times ({type(exc).__name__})"
                raise WorkerLost(died) from None
            self.pending.popleft()
            item = next(todo, None)
            if item is not None:
                self.pending.append(self.remote.remote(self.key, self.payload_box, self.init, self.task, item))
            yield result

    def close(self) -> None:
        for ref in self.pending:  # queued episodes do not start; a running one is stopped
            self.ray.cancel(ref, force=True)
        self.pending.clear()
        if self.owns_ray:
            self.ray.shutdown()


def make_executor(executor: str, init: Callable[[Any], Any], task: Callable[[Any, Any], Any], payload: Any, *,
                  workers: int = 1, items: int = 0, ray_address: str | None = None,
                  device: str = "cpu") -> EpisodeExecutor:
    """The executor named ``executor`` (one of :data:`EXECUTORS`); ``process`` with one worker (or at most
    one item) runs in this process."""
    if executor == "ray":
        return RayEpisodeExecutor(init, task, payload, ray_address, device)
    if executor != "process":
        raise ValueError(f"executor must be one of {list(EXECUTORS)}, got {executor!r}")
    if workers == 1 or items <= 1:
        return InProcessExecutor(init, task, payload)
    return ProcessPoolEpisodeExecutor(init, task, payload, workers)
