"""
Multi-seed sweeps: every (variant, seed) is an independent ``run_experiment`` job with one torch
thread, run by a process pool on this machine (``backend="local"``) or by a Ray cluster
(``backend="ray"``, the optional extra ``pip install "sb3-remaster[ray]"``). Jobs resume from their
checkpoints and finished ones are skipped, so a sweep that was stopped is continued by running the
same command again.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import signal
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from remaster_lab.experiments.overrides import resolve_settings
from remaster_lab.experiments.protocol import PAPER_PROTOCOL, Protocol
from remaster_lab.experiments.run_dir import PROGRESS_FILE, read_json
from remaster_lab.experiments.runner import check_plan, check_run_dir, make_config, run_dir_for, run_experiment
from remaster_lab.experiments.variants import Variant, get_variant

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Job:
    """One (variant, seed) run of a sweep, with everything a worker needs (picklable)."""

    variant: Variant
    seed: int
    out: str
    protocol: dict[str, Any]
    overrides: dict[str, Any]
    device: str
    checkpoint_minutes: float
    #: A job that starts after this file appeared does not run (a Ctrl-C stops the queued jobs too).
    stop_file: str | None = None

    @property
    def name(self) -> str:
        return f"{self.variant.name} seed {self.seed}"

    @property
    def run_dir(self) -> Path:
        return run_dir_for(self.out, self.variant, self.seed)


def run_job(job: Job) -> dict[str, Any]:
    """Run one job in this process with one torch thread (what the pool's and Ray's workers call)."""
    if job.stop_file is not None and os.path.exists(job.stop_file):
        return {"status": "interrupted", "episodes": 0, "timesteps": 0, "seconds": 0.0}
    torch.set_num_threads(1)
    result = run_experiment(
        job.variant,
        job.seed,
        job.out,
        protocol=Protocol.from_dict(job.protocol),
        overrides=job.overrides,
        device=job.device,
        checkpoint_minutes=job.checkpoint_minutes,
        torch_threads=1,
        handle_signals=True,
    )
    return {
        "status": result.status,
        "episodes": result.episodes,
        "timesteps": result.timesteps,
        "seconds": result.seconds,
    }


def _pool_worker_init() -> None:
    # Ctrl-C reaches the whole process group: idle workers ignore it, and a running job's own handler
    # (run_experiment's handle_signals) checkpoints and stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class SweepResult:
    """Outcome of ``run_sweep``: job names by what happened to them, and the failures' errors."""

    finished: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    interrupted: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed and not self.interrupted


class _Display:
    """Jobs done / running / queued, and one bar per running job (episodes of its protocol)."""

    def __init__(
        self, jobs: Sequence[Job], n_skipped: int, enabled: bool, console: Console | None = None
    ) -> None:
        self.jobs = list(jobs)
        self.console = console or Console(stderr=True)
        self.enabled = enabled
        self.started = time.time()
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=self.console,
            disable=not enabled,
        )
        self.total = len(self.jobs) + n_skipped
        self.done = n_skipped
        self.failed = 0
        self.overall = self.progress.add_task("jobs done", total=self.total, completed=self.done, info="")
        self.job_tasks: dict[str, TaskID] = {}
        self.finished: set[str] = set()
        self._last_line = time.monotonic()

    def __enter__(self) -> _Display:
        self.progress.__enter__()
        return self

    def __exit__(self, *args: Any) -> None:
        self.refresh()
        self.progress.__exit__(*args)

    def print(self, text: str) -> None:
        if self.enabled:
            self.progress.console.print(text, highlight=False)

    def job_finished(self, job: Job, outcome: str) -> None:
        self.finished.add(job.name)
        self.done += 1
        self.failed += outcome.startswith("failed")
        if job.name in self.job_tasks:
            self.progress.remove_task(self.job_tasks.pop(job.name))
        self.print(f"[{self.done}/{self.total}] {job.name}: {outcome}")

    def refresh(self) -> None:
        running = 0
        for job in self.jobs:
            if job.name in self.finished:
                continue
            info = read_json(job.run_dir / PROGRESS_FILE)
            if not info or info.get("status") != "running" or info.get("updated", 0) < self.started:
                continue
            running += 1
            rate = info.get("success_rate_100")
            text = (
                f"phase {info['phase_position']}/{info['n_phases']} {info['sequence']} "
                f"{info['phase_episodes']}/{info['phase_budget']}"
                + ("" if rate is None else f"  success {rate:.2f}")
            )
            if job.name not in self.job_tasks:
                self.job_tasks[job.name] = self.progress.add_task(
                    f"  {job.name}", total=info["episodes_total"], info=""
                )
            self.progress.update(self.job_tasks[job.name], completed=info["episodes"], info=text)
        queued = self.total - self.done - running
        summary = f"{running} running, {max(queued, 0)} queued" + (
            f", {self.failed} failed" if self.failed else ""
        )
        self.progress.update(self.overall, completed=self.done, info=summary)
        if self.enabled and not self.console.is_terminal and time.monotonic() - self._last_line > 60:
            self._last_line = time.monotonic()
            self.print(f"jobs: {self.done}/{self.total} done, {summary}")


def make_jobs(
    variants: Sequence[str | Variant],
    seeds: Sequence[int],
    out: str | os.PathLike[str],
    protocol: Protocol | None = None,
    overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
    checkpoint_minutes: float = 5.0,
) -> list[tuple[Job, str]]:
    """The sweep's jobs, variant-major, each with its run directory's status (``check_run_dir``:
    new, resume, extend or done); checks every run directory's settings first."""
    protocol = PAPER_PROTOCOL if protocol is None else protocol
    jobs = []
    unique = list({variant.name: variant for variant in (get_variant(v) for v in variants)}.values())
    for variant in unique:
        for seed in dict.fromkeys(int(seed) for seed in seeds):
            job = Job(
                variant,
                int(seed),
                str(out),
                protocol.to_dict(),
                dict(overrides or {}),
                device,
                checkpoint_minutes,
            )
            settings = resolve_settings(variant, overrides)
            check_plan(variant, protocol, settings)
            jobs.append((job, check_run_dir(job.run_dir, make_config(variant, seed, protocol, settings))))
    return jobs


def run_sweep(
    variants: Sequence[str | Variant],
    seeds: Sequence[int],
    out: str | os.PathLike[str],
    protocol: Protocol | None = None,
    overrides: Mapping[str, Any] | None = None,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    device: str = "cpu",
    checkpoint_minutes: float = 5.0,
    show_progress: bool = True,
) -> SweepResult:
    """
    Run every (variant, seed) through the protocol, each as its own job with one torch thread.

    :param variants: Variant names (or ``Variant`` objects).
    :param seeds: Seeds.
    :param out: Root directory; job (v, s) writes ``out/v/seed_s`` (see ``run_experiment``).
    :param protocol: The phases (default: the paper's).
    :param overrides: Arguments over the variants' (``resolve_settings``), the same for every job.
    :param backend: ``"local"``: a process pool here; ``"ray"``: Ray tasks with ``num_cpus=1``.
    :param workers: Jobs at once. Local default: the number of CPUs. Ray: at most this many in
        flight (default: as many as the cluster schedules); without ``address`` also the CPUs of
        the local Ray instance.
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); ``None`` starts
        a local instance. The workers must see ``out`` (a shared file system) and have this package.
    :param device: Torch device of every job.
    :param checkpoint_minutes: Checkpoint interval of every job.
    :param show_progress: Show the progress display (on stderr).
    :return: The jobs by outcome. Finished runs are skipped, interrupted ones resume next time.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    all_jobs = make_jobs(variants, seeds, out, protocol, overrides, device, checkpoint_minutes)
    result = SweepResult()
    jobs = []
    for job, status in all_jobs:
        if status == "done":
            result.skipped.append(job.name)
        else:
            jobs.append(job)
    with _Display(jobs, len(result.skipped), show_progress) as display:
        if result.skipped:
            display.print(f"{len(result.skipped)} job(s) already done, skipped")
        if jobs:
            runner = _run_local if backend == "local" else _run_ray
            runner(jobs, workers, address, result, display)
    return result


def _record(
    result: SweepResult, display: _Display, job: Job, outcome: dict[str, Any] | None, error: str | None
) -> None:
    if error is not None:
        result.failed[job.name] = error
        last_line = error.strip().splitlines()[-1] if error.strip() else "error"
        display.job_finished(job, f"failed: {last_line} (traceback in {job.run_dir / 'error.txt'})")
        return
    assert outcome is not None
    status = outcome["status"]
    {"finished": result.finished, "skipped": result.skipped, "interrupted": result.interrupted}[
        status
    ].append(job.name)
    detail = f"{outcome['episodes']} episodes, {outcome['timesteps']} steps, {outcome['seconds']:.0f} s"
    display.job_finished(job, f"{status} ({detail})")


def _run_local(
    jobs: list[Job], workers: int | None, address: str | None, result: SweepResult, display: _Display
) -> None:
    if address is not None:
        raise ValueError("address is for the ray backend")
    n_workers = min(len(jobs), workers or os.cpu_count() or 1)
    context = multiprocessing.get_context("spawn")
    stop_file = Path(jobs[0].out) / f".sweep-stop-{os.getpid()}-{time.time_ns()}"
    pool = concurrent.futures.ProcessPoolExecutor(
        n_workers, mp_context=context, initializer=_pool_worker_init
    )
    futures = {pool.submit(run_job, dataclasses.replace(job, stop_file=str(stop_file))): job for job in jobs}
    try:
        pending = set(futures)
        while pending:
            done, pending = concurrent.futures.wait(
                pending, timeout=1.0, return_when=concurrent.futures.FIRST_COMPLETED
            )
            for future in done:
                error = future.exception()
                text = None if error is None else "".join(traceback.format_exception(error))
                _record(result, display, futures[future], None if error else future.result(), text)
            display.refresh()
    except KeyboardInterrupt:
        display.print("interrupted: the running jobs checkpoint and stop; run the same command to resume")
        stop_file.parent.mkdir(parents=True, exist_ok=True)
        stop_file.touch()  # the jobs already queued in the pool return at once
        for process in list(getattr(pool, "_processes", {}).values()):  # signal them if Ctrl-C did not
            try:
                os.kill(process.pid, signal.SIGINT)
            except (ProcessLookupError, PermissionError):
                pass
        for future, job in futures.items():
            if future.cancel():
                result.interrupted.append(job.name)
        for future, job in futures.items():
            if not future.cancelled():
                try:
                    _record(result, display, job, future.result(), None)
                except Exception:
                    result.interrupted.append(job.name)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        stop_file.unlink(missing_ok=True)


def _run_ray(
    jobs: list[Job], workers: int | None, address: str | None, result: SweepResult, display: _Display
) -> None:
    try:
        import ray
    except ImportError:
        raise ImportError('the ray backend needs Ray: pip install "sb3-remaster[ray]"') from None
    started_here = not ray.is_initialized()
    if started_here:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    remote_job = ray.remote(num_cpus=1, max_retries=1)(run_job)
    queue = list(jobs)
    in_flight: dict[Any, Job] = {}
    limit = workers or len(jobs)
    try:
        while queue or in_flight:
            while queue and len(in_flight) < limit:
                job = queue.pop(0)
                in_flight[remote_job.remote(job)] = job
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
            for ref in ready:
                job = in_flight.pop(ref)
                try:
                    _record(result, display, job, ray.get(ref), None)
                except Exception as error:  # RayTaskError carries the worker's traceback
                    _record(result, display, job, None, str(error))
            display.refresh()
    except KeyboardInterrupt:
        display.print("interrupted; the jobs' checkpoints remain: run the same command to resume")
        result.interrupted.extend(job.name for job in [*in_flight.values(), *queue])
        for ref in in_flight:
            ray.cancel(ref)
        raise
    finally:
        if started_here:
            ray.shutdown()
