"""Running a study plan's jobs in dependency order, in parallel worker processes.

A job starts once the jobs it depends on have finished (a participant's training after
their collection; evaluations after the models they use). With ``jobs=1`` everything
runs in this process, one job at a time; with more, a pool of ``spawn``-started worker
processes (never ``fork``: the parent may hold threads, and torch does not like being
forked). Workers report progress through a queue to the parent, which alone draws it.

A job that fails is recorded with its message and the study goes on: what depends on
it is skipped with the reason, everything else still runs, and a rerun picks up from
the files (see :mod:`kneeclinic.study.jobs`).
"""

from __future__ import annotations

import multiprocessing
import queue as queue_module
import signal
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from kneeclinic.errors import describe_exception
from kneeclinic.plugins import PluginRegistry, load_plugins
from kneeclinic.study.jobs import run_job
from kneeclinic.study.plan import CollectJob, Job, StudyPlan, TrainJob


class StudyProgress(Protocol):
    """What the scheduler tells whoever shows progress (the CLI's display, a test's recorder)."""

    def started(self, job: Job) -> None: ...
    def event(self, job: Job, kind: str, details: dict[str, Any]) -> None: ...
    def finished(self, job: Job, error: str | None) -> None: ...
    def skipped(self, job: Job, reason: str) -> None: ...


class SilentProgress:
    """Progress that shows nothing."""

    def started(self, job: Job) -> None:
        pass

    def event(self, job: Job, kind: str, details: dict[str, Any]) -> None:
        pass

    def finished(self, job: Job, error: str | None) -> None:
        pass

    def skipped(self, job: Job, reason: str) -> None:
        pass


@dataclass
class ScheduleOutcome:
    """How every job ended: key -> None (done), or the error / skip reason."""

    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.skipped


def _priority(plan: StudyPlan, job: Job) -> tuple[int, int]:
    """Start order among ready jobs: what others wait on first, the longest work first.

    The non-personalized source's collection and training come before everyone else's
    (every non-personalized evaluation waits for them), then trainings (the longest
    jobs), then collections, then evaluations.
    """
    source = plan.study.non_personalized
    is_source = source is not None and job.participant.id == source.id
    rank = 0 if isinstance(job, TrainJob) else 1 if isinstance(job, CollectJob) else 2
    return (0 if is_source and rank < 2 else 1, rank)


_WORKER_REGISTRY: PluginRegistry | None = None
_WORKER_EVENTS: Any = None


def _init_worker(plugins_dirs: Sequence[str], events: Any) -> None:
    """In each worker: load the plugins once, keep the progress queue, leave Ctrl-C to the parent."""
    global _WORKER_REGISTRY, _WORKER_EVENTS
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the workers, once
    _WORKER_REGISTRY = load_plugins([Path(p) for p in plugins_dirs])
    _WORKER_EVENTS = events


def _run_in_worker(job: Job, out: str, plan: StudyPlan) -> None:
    assert _WORKER_REGISTRY is not None
    events = _WORKER_EVENTS
    run_job(job, Path(out), plan, _WORKER_REGISTRY, report=lambda kind, details: events.put((job.key, kind, details)))


def run_plan(
    plan: StudyPlan,
    out: Path,
    *,
    jobs: int = 1,
    registry: PluginRegistry | None = None,
    plugins_dirs: Sequence[Path] = (),
    progress: StudyProgress | None = None,
) -> ScheduleOutcome:
    """Run every job of ``plan`` into ``out``; see the module docstring."""
    progress = progress or SilentProgress()
    outcome = ScheduleOutcome()
    started_at = time.perf_counter()
    by_key = {job.key: job for job in plan.jobs}
    waiting = sorted(plan.jobs, key=lambda j: _priority(plan, j))

    def blocked_reason(job: Job) -> str | None:
        for dep in plan.depends_on(job):
            if dep in outcome.failed or dep in outcome.skipped:
                return f"needs {by_key[dep].title}, which did not finish"
        return None

    def ready(job: Job) -> bool:
        return all(dep in outcome.done for dep in plan.depends_on(job))

    def settle_blocked() -> None:
        for job in list(waiting):
            reason = blocked_reason(job)
            if reason is not None:
                waiting.remove(job)
                outcome.skipped[job.key] = reason
                progress.skipped(job, reason)

    def finished(job: Job, error: BaseException | None) -> None:
        if error is None:
            outcome.done.append(job.key)
            progress.finished(job, None)
        else:
            outcome.failed[job.key] = describe_exception(error)
            progress.finished(job, outcome.failed[job.key])

    if jobs <= 1:
        registry = registry or load_plugins(list(plugins_dirs))
        while waiting:
            settle_blocked()
            job = next((j for j in waiting if ready(j)), None)
            if job is None:
                break
            waiting.remove(job)
            progress.started(job)
            try:
                run_job(job, out, plan, registry, report=lambda kind, details, job=job: progress.event(job, kind, details))
            except Exception as exc:
                finished(job, exc)
            else:
                finished(job, None)
        outcome.wall_s = time.perf_counter() - started_at
        return outcome

    context = multiprocessing.get_context("spawn")
    events = context.Queue()
    running: dict[Future[None], Job] = {}
    pool = ProcessPoolExecutor(
        max_workers=jobs, mp_context=context, initializer=_init_worker,
        initargs=([str(p) for p in plugins_dirs], events),
    )
    try:
        try:
            while waiting or running:
                settle_blocked()
                while len(running) < jobs:
                    job = next((j for j in waiting if ready(j)), None)
                    if job is None:
                        break
                    waiting.remove(job)
                    progress.started(job)
                    running[pool.submit(_run_in_worker, job, str(out), plan)] = job
                if not running:
                    break
                done, _ = wait(list(running), timeout=0.1, return_when=FIRST_COMPLETED)
                _drain(events, by_key, progress)
                for future in done:
                    finished(running.pop(future), future.exception())
        except BaseException:
            # Ctrl-C or a crash here: stop the workers now; what they were writing is
            # left under temporary names, which a rerun removes and redoes
            processes = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.terminate()
            for process in processes:
                process.join(timeout=5)
            raise
        _drain(events, by_key, progress)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        events.close()
    outcome.wall_s = time.perf_counter() - started_at
    return outcome


def _drain(events: Any, by_key: dict[str, Job], progress: StudyProgress) -> None:
    while True:
        try:
            key, kind, details = events.get_nowait()
        except queue_module.Empty:
            return
        except (EOFError, OSError):  # the queue was closed while stopping
            return
        progress.event(by_key[key], kind, details)


__all__ = ["ScheduleOutcome", "SilentProgress", "StudyProgress", "run_plan"]
