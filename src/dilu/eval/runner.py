"""Where evaluation episodes run: in turn, on threads, on a local process pool, or on Ray.

Every runner executes the same `run_task` on the same picklable `EpisodeTask`, and a
task builds its own agent and environment, so the records are identical whichever
runner ran them. Threads suit LLM-bound agents (the model call is I/O and the calls of
concurrent episodes overlap); processes and Ray suit CPU-bound ones. Episodes that talk
to the same LLM server share its client through an `LLMClientPool`, which the run (or
the worker process) owns and closes.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import multiprocessing.util
import os
import queue
import signal
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dilu.config import HighwaySetting
from dilu.envs.base import Environment
from dilu.episode import run_episode
from dilu.errors import ConfigError, DiLuError, MissingDependencyError
from dilu.eval.report import AgentInfo, Detail, EpisodeRecord
from dilu.llm.base import LLMClient
from dilu.llm.pool import LLMClientPool
from dilu.policy import Policy

__all__ = [
    "AgentFactory",
    "EnvFactory",
    "EpisodeTask",
    "ProcessRunner",
    "RayRunner",
    "Runner",
    "SequentialRunner",
    "ThreadRunner",
    "highway_env",
    "make_runner",
    "run_task",
]

logger = logging.getLogger(__name__)

AgentFactory = Callable[..., Policy]
"""Makes a fresh driver; called once per episode (in the worker that runs it), with no
arguments, or with ``clients=`` (the run's `LLMClientPool`) for a task that shares them."""

EnvFactory = Callable[[HighwaySetting, bool], Environment]
"""Makes a fresh environment for a setting; the flag asks for rendering (videos)."""


def highway_env(setting: HighwaySetting, render: bool = False) -> Environment:
    """The default environment factory: `HighwayEnvironment` (smooth frames when rendering)."""
    from dilu.envs.highway import HighwayEnvironment

    return HighwayEnvironment(setting, render=render, record_substeps=render)


@dataclass(frozen=True)
class EpisodeTask:
    """Everything one worker needs to run and record one episode.

    Attributes:
        agent: the agent factory (picklable for the process and Ray runners).
        info: the agent as records describe it.
        setting: the full setting.
        seed: the environment seed.
        max_steps: decision limit, if any.
        env_factory: the environment factory (picklable likewise).
        detail: how much of the episode the record keeps.
        fingerprint: the task's fingerprint, stored in the record.
        video: where to write the episode's video (``None`` for no video).
        video_name: the video's name as the record gives it.
        shares_clients: ``agent`` takes ``clients=``, the run's shared LLM clients
            (the factories `dilu.eval.evaluate` makes of agent specs do).
    """

    agent: AgentFactory
    info: AgentInfo
    setting: HighwaySetting
    seed: int
    max_steps: int | None
    env_factory: EnvFactory
    detail: Detail
    fingerprint: str
    video: str | None = None
    video_name: str | None = None
    shares_clients: bool = False


def run_task(task: EpisodeTask, clients: LLMClientPool | None = None) -> EpisodeRecord:
    """Build the task's agent and environment, run the episode and record it.

    Failures while driving become an episode with outcome ``error``; failures while
    building the agent or environment raise, since every other episode would fail too.

    Args:
        task: the episode.
        clients: LLM clients shared with the run's other episodes, for a task that
            shares them; the agent's own client is closed after the episode.
    """
    policy = task.agent(clients=clients) if task.shares_clients else task.agent()
    if not isinstance(policy, Policy):
        raise ConfigError(
            f"the factory of agent {task.info.name!r} returned {type(policy).__name__}, "
            "not a dilu.Policy"
        )
    render = task.video is not None
    env = task.env_factory(task.setting, render)
    frames: list[np.ndarray] | None = [] if render and not hasattr(env, "take_frames") else None
    try:
        result = run_episode(policy, env, task.seed, max_steps=task.max_steps, frames=frames)
        video = _write_video(task, env, frames, len(result.steps)) if render else None
    finally:
        env.close()
        _release(policy, clients)
    record = EpisodeRecord.from_episode(
        result,
        agent=task.info,
        setting=task.setting.name,
        env_id=task.setting.env_id,
        seed=task.seed,
        max_steps=task.max_steps,
        task_fingerprint=task.fingerprint,
        detail=task.detail,
    )
    if video is not None:
        record.video = video
    return record


def _write_video(
    task: EpisodeTask, env: Environment, frames: list[np.ndarray] | None, decisions: int
) -> str | None:
    assert task.video is not None
    fps = task.setting.policy_frequency
    if frames is None:
        frames = list(env.take_frames())  # type: ignore[attr-defined]
        per_decision = max(1, round((len(frames) - 1) / max(decisions, 1)))
        fps = per_decision * task.setting.policy_frequency
    if not frames:
        logger.warning("no frames for the video of %s seed %s", task.info.name, task.seed)
        return None
    try:
        from dilu.eval.video import write_video

        Path(task.video).parent.mkdir(parents=True, exist_ok=True)
        write_video(frames, Path(task.video), fps=fps)
    except (DiLuError, OSError) as exc:
        logger.warning("could not write the video %s: %s", task.video, exc)
        return None
    return task.video_name or task.video


def _release(policy: Policy, clients: LLMClientPool | None) -> None:
    llm = getattr(policy, "llm", None)
    if isinstance(llm, LLMClient) and not (clients is not None and clients.shares(llm)):
        try:
            llm.close()
        except Exception:  # noqa: BLE001 - releasing must not hide the episode's result
            logger.debug("closing the LLM client failed", exc_info=True)


class Runner(ABC):
    """Runs episode tasks and yields their records as they finish.

    Args:
        workers: episodes run at once.
    """

    kind: str = "runner"

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ConfigError(f"workers must be at least 1, got {workers}")
        self.workers = workers

    @abstractmethod
    def run(self, tasks: Sequence[EpisodeTask]) -> Iterator[EpisodeRecord]:
        """Run every task; yield each record when its episode ends (in any order)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"


class SequentialRunner(Runner):
    """Runs the episodes one after another in this process."""

    kind = "sequential"

    def __init__(self, workers: int = 1) -> None:
        super().__init__(1)

    def run(self, tasks: Sequence[EpisodeTask]) -> Iterator[EpisodeRecord]:
        """Run the tasks in order, sharing LLM clients among them."""
        with LLMClientPool() as clients:
            for task in tasks:
                yield run_task(task, clients)


class _PoolRunner(Runner):
    def _executor(self) -> cf.Executor:
        raise NotImplementedError

    def _abandon(self, executor: cf.Executor) -> None:
        """Stop the running episodes of a run that ends early, where that is possible."""

    def _submit(
        self, executor: cf.Executor, task: EpisodeTask, clients: LLMClientPool
    ) -> cf.Future[EpisodeRecord]:
        """Start one task, sharing this run's LLM clients (threads of this process)."""
        return executor.submit(run_task, task, clients)

    def run(self, tasks: Sequence[EpisodeTask]) -> Iterator[EpisodeRecord]:
        """Run the tasks ``workers`` at a time.

        A failing task, an interrupt (Ctrl-C, or SIGTERM under ``dilu``) or a caller
        that stops iterating ends the run: tasks not started are cancelled and, on the
        process runner, running ones are stopped, since their records would be lost.
        """
        if not tasks:
            return
        executor = self._executor()
        clients = LLMClientPool()
        finished = False
        try:
            futures = [self._submit(executor, t, clients) for t in tasks]
            for future in cf.as_completed(futures):
                yield future.result()
            finished = True
        finally:
            if not finished:
                self._abandon(executor)
            executor.shutdown(wait=True, cancel_futures=True)
            clients.close()


class ThreadRunner(_PoolRunner):
    """Runs ``workers`` episodes at once on threads of this process.

    Each episode has its own agent and environment; the environment steps take
    turns on the interpreter lock while LLM requests overlap, so LLM-bound
    evaluations speed up nearly by ``workers``.
    """

    kind = "thread"

    def _executor(self) -> cf.Executor:
        return cf.ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="dilu-eval")


class ProcessRunner(_PoolRunner):
    """Runs episodes on a local process pool.

    With ``threads`` = 1 each of the ``workers`` processes runs one episode at a
    time. With more, the tasks are dealt out to the processes in turn and each
    process runs ``threads`` episodes at once on threads: LLM requests overlap as
    on the thread runner, while environment steps use every process's core.
    Agent and environment factories must be picklable (an `AgentSpec`, a
    module-level function).

    ``start_method`` ``"spawn"`` (the default) starts clean interpreters, which
    import dilu afresh (seconds each); ``"fork"`` (POSIX) starts in milliseconds but
    is only safe when this process runs no other threads, such as a notebook kernel's
    or an in-process server's.

    Workers leave nothing behind: they ignore Ctrl-C (this process stops them when
    its run ends early), and each one exits within about a second of this process
    dying, even by SIGKILL (a parent-death signal on Linux, a watch thread
    everywhere), so no worker or resource tracker lives on under PID 1. Each worker
    owns the LLM clients its episodes share, and closes them when it exits.

    Args:
        workers: processes.
        threads: concurrent episodes per process.
        start_method: ``"spawn"``, ``"fork"`` or ``"forkserver"``.
    """

    kind = "process"

    def __init__(self, workers: int = 1, threads: int = 1, start_method: str = "spawn") -> None:
        super().__init__(workers)
        if threads < 1:
            raise ConfigError(f"threads must be at least 1, got {threads}")
        if start_method not in multiprocessing.get_all_start_methods():
            raise ConfigError(
                f"start_method {start_method!r} is not available here; use one of "
                f"{multiprocessing.get_all_start_methods()}"
            )
        self.threads = threads
        self.start_method = start_method

    def __repr__(self) -> str:
        return (
            f"ProcessRunner(workers={self.workers}, threads={self.threads}, "
            f"start_method={self.start_method!r})"
        )

    def _executor(self) -> cf.Executor:
        return self._pool()

    def _pool(self, results: Any = None) -> cf.ProcessPoolExecutor:
        context = multiprocessing.get_context(self.start_method)
        # A forkserver's children are the server's, not ours: nothing to compare at start.
        owner = None if self.start_method == "forkserver" else os.getpid()
        # The parent-death signal fires when the *thread* that started a worker ends;
        # only the main thread lasts as long as the process.
        deathsig = threading.current_thread() is threading.main_thread()
        return cf.ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=context,
            initializer=_init_worker,
            initargs=(owner, deathsig, results),
        )

    def _abandon(self, executor: cf.Executor) -> None:
        _stop_workers(executor)

    def _submit(
        self, executor: cf.Executor, task: EpisodeTask, clients: LLMClientPool
    ) -> cf.Future[EpisodeRecord]:
        """Start one task in a worker, which shares its own clients (a pool does not pickle)."""
        return executor.submit(_run_in_worker, task)

    def run(self, tasks: Sequence[EpisodeTask]) -> Iterator[EpisodeRecord]:
        """Run the tasks; yield each record as its episode ends."""
        if self.threads == 1:
            yield from super().run(tasks)
            return
        if not tasks:
            return
        context = multiprocessing.get_context(self.start_method)
        results: Any = context.Queue()
        executor = self._pool(results)
        finished = False
        try:
            batches = [list(tasks[i :: self.workers]) for i in range(self.workers)]
            futures = [executor.submit(_run_batch, b, self.threads) for b in batches if b]
            received = 0
            while received < len(tasks):
                try:
                    record = results.get(timeout=0.2)
                except queue.Empty:
                    failed = [f for f in futures if f.done() and f.exception() is not None]
                    if failed:
                        failed[0].result()  # raises the worker's exception
                    continue
                received += 1
                yield record
            finished = True
        finally:
            if not finished:
                _stop_workers(executor)
            executor.shutdown(wait=True, cancel_futures=True)
            results.close()


def _stop_workers(executor: cf.Executor) -> None:
    """Terminate a process pool's workers at once, mid-task or not."""
    terminate = getattr(executor, "terminate_workers", None)  # Python 3.14+
    if terminate is not None:
        terminate()
        return
    # Older Pythons have no public way; the pool keeps its processes in _processes.
    processes: dict[int, Any] = getattr(executor, "_processes", None) or {}
    for process in list(processes.values()):
        if process.is_alive():
            process.terminate()


_results_queue: Any = None
_worker_clients: LLMClientPool | None = None

_PARENT_POLL_S = 0.5
_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def _init_worker(owner: int | None, deathsig: bool, results: Any) -> None:
    """Set up a pool worker: its results queue, Ctrl-C left to the owner, a parent watch.

    Args:
        owner: the pid of the process that made the pool, when it is this worker's
            parent; ``None`` when a fork server started the worker.
        deathsig: also ask Linux for SIGTERM when the parent dies.
        results: the queue `_run_batch` sends records on, if any.
    """
    global _results_queue, _worker_clients
    _results_queue = results
    # The worker owns the clients its episodes share; they are closed as it exits.
    _worker_clients = LLMClientPool()
    multiprocessing.util.Finalize(_worker_clients, _worker_clients.close, exitpriority=10)
    # On Ctrl-C the owner gets the KeyboardInterrupt and stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if deathsig and sys.platform.startswith("linux"):
        _set_parent_death_signal()
    parent = os.getppid()
    if owner is not None and parent != owner:
        os._exit(1)  # the owner died before this worker got here
    threading.Thread(
        target=_exit_when_orphaned, args=(parent,), name="dilu-parent-watch", daemon=True
    ).start()


def _set_parent_death_signal() -> None:
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            logger.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
    except (OSError, AttributeError):
        logger.debug("no prctl here; the parent watch thread alone ends orphaned workers")


def _exit_when_orphaned(parent: int) -> None:
    """End this worker once its parent is gone (it is then re-parented to another)."""
    while os.getppid() == parent:
        time.sleep(_PARENT_POLL_S)
    os._exit(1)


def _run_in_worker(task: EpisodeTask) -> EpisodeRecord:
    """In a worker process: run one task with the worker's shared LLM clients."""
    return run_task(task, _worker_clients)


def _run_on_ray(task: EpisodeTask) -> EpisodeRecord:
    """In a Ray worker: run one task; the clients it makes are closed when it ends."""
    with LLMClientPool() as clients:
        return run_task(task, clients)


def _run_batch(tasks: list[EpisodeTask], threads: int) -> int:
    """In a worker process: run ``tasks`` on ``threads`` threads, sending each record back."""
    count = 0
    for record in ThreadRunner(threads).run(tasks):
        _results_queue.put(record)
        count += 1
    return count


class RayRunner(Runner):
    """Runs the episodes as Ray tasks, one CPU each, ``workers`` at a time.

    Connects to a running Ray cluster when ``address`` is given, or else the
    ``RAY_ADDRESS`` environment variable (or one is already initialised); otherwise
    starts a local one with ``workers`` CPUs and stops it when the run ends.

    A task whose worker process dies, alone or with its whole node, is run again
    (up to ``max_retries`` times) on a node that is still there; its record is
    yielded once. A task that raises is not retried: it would fail the same way.
    When the run ends early, the tasks still pending are cancelled.

    Args:
        workers: episodes at once on a local cluster.
        address: a Ray cluster address, e.g. ``"auto"`` or ``"127.0.0.1:6379"``.
        max_retries: reruns of a task whose worker or node died.

    Raises:
        ConfigError: ``workers`` is below 1 or ``max_retries`` below 0.
    """

    kind = "ray"

    def __init__(self, workers: int = 1, address: str | None = None, max_retries: int = 3) -> None:
        super().__init__(workers)
        if max_retries < 0:
            raise ConfigError(f"max_retries must be 0 or more, got {max_retries}")
        self.address = address
        self.max_retries = max_retries

    def __repr__(self) -> str:
        return (
            f"RayRunner(workers={self.workers}, address={self.address!r}, "
            f"max_retries={self.max_retries})"
        )

    def run(self, tasks: Sequence[EpisodeTask]) -> Iterator[EpisodeRecord]:
        """Submit every task and yield records as Ray finishes them."""
        try:
            import ray
        except ImportError as exc:
            raise MissingDependencyError("ray", "ray", "The Ray runner") from exc
        if not tasks:
            return
        started = False
        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            address = self.address or os.environ.get("RAY_ADDRESS")
            if address:
                ray.init(address=address, **options)
            else:
                ray.init(num_cpus=self.workers, **options)
            started = True
        pending: list[Any] = []
        try:
            remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(
                _run_on_ray
            )
            pending = [remote.remote(t) for t in tasks]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        record = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        # Ray's wrapper is also the task's exception class, but its message
                        # is the worker's whole traceback; dilu's errors carry their own.
                        if isinstance(exc.cause, DiLuError):
                            raise exc.cause from None
                        raise
                    yield record
        finally:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - cancelling must not hide why the run ended
                    logger.debug("could not cancel a Ray task", exc_info=True)
            if started:
                ray.shutdown()


_RUNNERS: dict[str, type[Runner]] = {
    "sequential": SequentialRunner,
    "thread": ThreadRunner,
    "process": ProcessRunner,
    "ray": RayRunner,
}


def make_runner(
    kind: str | Runner = "sequential",
    workers: int = 1,
    threads: int = 1,
    start_method: str = "spawn",
    address: str | None = None,
) -> Runner:
    """The runner named ``kind`` (``sequential``, ``thread``, ``process`` or ``ray``).

    A `Runner` instance passes through unchanged. ``threads`` (episodes at once per
    process) and ``start_method`` apply to the process runner only, ``address`` (a
    Ray cluster to connect to) to the Ray runner only.

    Raises:
        ConfigError: the kind is unknown, or ``workers`` or ``threads`` is below 1.
    """
    if isinstance(kind, Runner):
        return kind
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    cls = _RUNNERS.get(kind)
    if cls is None:
        raise ConfigError(f"unknown runner {kind!r}: use one of {sorted(_RUNNERS)}")
    if address is not None and cls is not RayRunner:
        raise ConfigError(f"address applies to the ray runner only, not to {kind!r}")
    if cls is ProcessRunner:
        return ProcessRunner(workers, threads, start_method)
    if threads != 1:
        raise ConfigError(f"threads applies to the process runner only, not to {kind!r}")
    if cls is RayRunner:
        return RayRunner(workers, address)
    return cls(workers)
