"""Train and test every row of a study, one ``lfplatform`` subprocess per step, resumable.

Layout under the study folder ``root``::

    study.json                       every invocation: command, commit, time
    ablate.lock                      flock held by the runner and its runs (one writer at a time); its pid
    ablate.log                       output of a --background runner
    <row>/seed<k>/fit/               the training run (checkpoints/, results_val.json when finished)
    <row>/seed<k>/test/              the test run (results_test.json, calibration_test.json when finished)
    <row>/seed<k>/fit.log, test.log  the subprocesses' output
    <row>/seed<k>/timing.json        wall seconds of fit (summed over resumes) and test

A step is finished when its results file exists; finished steps are never rerun. A fit that stopped leaves
``checkpoints/last.ckpt`` (written at every validation) and continues from it. Runs go seed by seed, so a study
stopped early has every row at the first seed before any at the second.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from lfplatform.atomic_files import write_text_atomic
from lfplatform.study.definition import Row, Study

PYTHON_CLI = [sys.executable, "-m", "lfplatform.cli"]
TIMING_FLUSH_SECONDS = 60.0  # how often a running step's wall time is added to timing.json
POLL_SECONDS = 0.2  # how often the runner looks at its running steps


class StudyBusyError(RuntimeError):
    """Another runner holds the study folder."""


def seed_directory(root: Path, row_key: str, seed: int) -> Path:
    return root / row_key / f"seed{seed}"


def checkpoint_of(root: Path, row: Row, seed: int) -> Path:
    """The checkpoint a row tests: its own final one, or that of the row it evaluates."""
    return seed_directory(root, row.evaluate or row.key, seed) / "fit" / "checkpoints" / "last.ckpt"


def fit_finished(root: Path, row_key: str, seed: int) -> bool:
    return (seed_directory(root, row_key, seed) / "fit" / "results_val.json").is_file()


def test_finished(root: Path, row_key: str, seed: int) -> bool:
    return (seed_directory(root, row_key, seed) / "test" / "results_test.json").is_file()


def row_state(root: Path, row: Row, seed: int) -> str:
    """``done`` (tested), ``trained`` (fit finished, test pending), ``partial`` (a checkpoint to resume from),
    or ``pending``."""
    if test_finished(root, row.key, seed):
        return "done"
    if row.trained and fit_finished(root, row.key, seed):
        return "trained"
    if row.trained and checkpoint_of(root, row, seed).is_file():
        return "partial"
    return "pending"


FIT_PROGRESS = re.compile(r"\] - step (\d+)/(\d+) .*?(?:, left (\S+))?$", re.MULTILINE)


def _last_progress(root: Path, row_key: str, seed: int) -> tuple[int, int, str] | None:
    """(step, total steps, time left as logged or "") of the last progress line of a run's fit log."""
    path = seed_directory(root, row_key, seed) / "fit.log"
    if not path.is_file():
        return None
    with open(path, "rb") as log:
        log.seek(max(0, path.stat().st_size - 16384))  # the progress lines come every few seconds
        tail = log.read().decode("utf-8", errors="replace")
    matches = FIT_PROGRESS.findall(tail)
    if not matches:
        return None
    step, total, left = matches[-1]
    return int(step), int(total), left


def fit_progress(root: Path, row_key: str, seed: int) -> str | None:
    """The last progress line of a run's fit log as ``step N/M`` (``, about H:MM:SS left`` when the log says),
    or None when the log has none: what ``--status`` shows for a fit that has not finished."""
    progress = _last_progress(root, row_key, seed)
    if progress is None:
        return None
    step, total, left = progress
    return f"step {step}/{total}" + (f", about {left} left" if left else "")


@dataclass(frozen=True)
class WorkLeft:
    """What a study has still to run: ``fits`` (a fit stopped part way counts the share of its steps left),
    ``tests``, and ``seconds``, their wall time at the mean of the finished fits' and tests' (NaN before one
    of each has finished)."""

    fits: float
    tests: int
    seconds: float


def _timing(directory: Path) -> dict[str, float]:
    """A run's timing.json ({} when absent or unreadable)."""
    try:
        return json.loads((directory / "timing.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def work_left(study: Study, root: Path) -> WorkLeft:
    """The fits and tests of ``study`` in ``root`` not finished yet, and about how long they take."""
    fit_seconds, test_seconds, fits, tests = [], [], 0.0, 0
    for seed, key in run_order(study):
        row, timing = study.rows[key], _timing(seed_directory(root, key, seed))
        state = row_state(root, row, seed)
        if row.trained and state in ("done", "trained"):
            fit_seconds += [timing["fit_seconds"]] if "fit_seconds" in timing else []
        elif row.trained:
            progress = _last_progress(root, key, seed)
            fits += 1.0 - (min(progress[0], progress[1]) / progress[1] if progress and progress[1] > 0 else 0.0)
        if state == "done":
            test_seconds += [timing["test_seconds"]] if "test_seconds" in timing else []
        else:
            tests += 1
    mean_fit = sum(fit_seconds) / len(fit_seconds) if fit_seconds else math.nan
    mean_test = sum(test_seconds) / len(test_seconds) if test_seconds else math.nan
    return WorkLeft(fits, tests, fits * (mean_fit if fits else 0.0) + tests * (mean_test if tests else 0.0))


def recorded_jobs(root: Path) -> int:
    """The ``--jobs`` of the study's latest recorded invocation (1 when none is recorded)."""
    try:
        command = json.loads((root / "study.json").read_text())["invocations"][-1]["command"]
        jobs = [a.split("=", 1)[1] for a in command if a.startswith("--jobs=")]
        return max(1, int(jobs[-1] if jobs else command[command.index("--jobs") + 1]))
    except (OSError, ValueError, KeyError, IndexError, TypeError, json.JSONDecodeError):
        return 1


def study_status(study: Study, root: Path) -> list[tuple[str, int, str]]:
    """(row key, seed, state) of every run, in run order."""
    return [(key, seed, row_state(root, study.rows[key], seed)) for seed, key in run_order(study)]


def run_order(study: Study, seeds: Iterable[int] | None = None, rows: Iterable[str] | None = None) -> list[tuple[int, str]]:
    """(seed, row key) pairs: seed-major; within a seed the trained rows first, then the evaluation-only ones."""
    keys = list(rows) if rows is not None else list(study.rows)
    ordered = [k for k in keys if study.rows[k].trained] + [k for k in keys if not study.rows[k].trained]
    return [(seed, key) for seed in (list(seeds) if seeds is not None else study.seeds) for key in ordered]


# ------------------------------------------------------------------------------------------------ the lock


class StudyLock:
    """An exclusive ``flock`` on ``root/ablate.lock``, held by the runner and inherited by the fit and test
    processes it starts, so that a study folder has one writer even when a runner dies before its child. The
    file holds the runner's pid, for messages only; the kernel releases the lock when the last holder exits."""

    def __init__(self, root: Path) -> None:
        root.mkdir(parents=True, exist_ok=True)
        self.path = root / "ablate.lock"
        self.descriptor = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(self.descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.descriptor)
            pid = lock_holder(root)
            raise StudyBusyError(
                f"another `lfplatform ablate`{f' (pid {pid})' if pid else ''} or a run it started is working on "
                f"{root}; wait for it (`lfplatform ablate --status`), or stop it and rerun to resume"
            ) from None
        os.ftruncate(self.descriptor, 0)
        os.write(self.descriptor, f"{os.getpid()}\n".encode())

    def release(self) -> None:
        os.close(self.descriptor)


def lock_holder(root: Path) -> int | None:
    """The pid written by the runner holding ``root``'s lock (0 if unreadable), or None when nobody holds it."""
    path = root / "ablate.lock"
    if not path.is_file():
        return None
    descriptor = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            return int(path.read_text().strip() or 0)
        except (OSError, ValueError):
            return 0
    finally:
        os.close(descriptor)
    return None


# ------------------------------------------------------------------------------------------------ provenance


def source_commit() -> str:
    """The git commit of the lfplatform source in use (``+dirty`` with uncommitted changes), or its version."""
    source = Path(__file__).resolve().parents[3]
    try:
        commit = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"lfplatform {version('lfplatform')} (not a git checkout)"
        except PackageNotFoundError:
            return "unknown"


def record_invocation(root: Path, study: Study, command: list[str]) -> None:
    path = root / "study.json"
    history = json.loads(path.read_text()) if path.is_file() else {"study": study.name, "invocations": []}
    history["source"] = study.source
    history["invocations"].append({
        "command": command,
        "commit": source_commit(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cpus": os.cpu_count(),
    })
    write_text_atomic(path, json.dumps(history, indent=2) + "\n")


# ------------------------------------------------------------------------------------------------ running


def _add_timing(directory: Path, stage: str, seconds: float) -> None:
    timing = _timing(directory)
    timing[f"{stage}_seconds"] = timing.get(f"{stage}_seconds", 0.0) + seconds
    write_text_atomic(directory / "timing.json", json.dumps(timing, indent=2) + "\n")


class RunningStep:
    """One lfplatform command of a run (its fit or its test), started at once, with its output appended to
    ``<directory>/<stage>.log`` and its wall time added to ``timing.json``: every ``TIMING_FLUSH_SECONDS`` while
    it runs (so that a runner killed outright, as at the end of a login session, leaves the time spent so far),
    and when it ends or is stopped."""

    def __init__(self, arguments: list[str], directory: Path, stage: str, lock: StudyLock) -> None:
        self.directory, self.stage = directory, stage
        self.counted = time.perf_counter()
        self.log = open(directory / f"{stage}.log", "a", encoding="utf-8")
        self.log.write(f"\n$ lfplatform {' '.join(arguments)}\n")
        self.log.flush()
        self.child = subprocess.Popen(PYTHON_CLI + arguments, stdout=self.log, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, pass_fds=(lock.descriptor,))

    def _count_elapsed(self) -> None:
        now = time.perf_counter()
        _add_timing(self.directory, self.stage, now - self.counted)
        self.counted = now

    def poll(self) -> int | None:
        """The command's exit status once it has ended, else None."""
        code = self.child.poll()
        if code is not None:
            self._count_elapsed()
            self.log.close()
        elif time.perf_counter() - self.counted >= TIMING_FLUSH_SECONDS:
            self._count_elapsed()
        return code

    def stop(self) -> None:
        if self.child.poll() is None:
            self.child.terminate()
            try:
                self.child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.child.kill()
                self.child.wait()
        if not self.log.closed:
            self._count_elapsed()
            self.log.close()


def dashboard_arguments(study: Study, row: Row, seed: int, stage: str) -> list[str]:
    """Overrides that group and tag a run on the W&B dashboard (configs/logger/wandb.yaml reads them): group
    <study>/<row> holds a row's seeds, tags study:, row:, seed:, stage: filter them, title
    <study>/<row>/seed<k>/<stage>. TensorBoard tells the runs apart by their directories."""
    def quoted(text: str) -> str:
        return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"

    tags = [f"study:{study.name}", f"row:{row.key}", f"seed:{seed}", f"stage:{stage}"]
    return [f"run_group={quoted(f'{study.name}/{row.key}')}", f"run_tags=[{','.join(map(quoted, tags))}]",
            f"run_title={quoted(f'{study.name}/{row.key}/seed{seed}/{stage}')}"]


def fit_arguments(study: Study, row: Row, seed: int, root: Path, extra: list[str]) -> list[str]:
    directory = seed_directory(root, row.key, seed) / "fit"
    arguments = ["fit", *study.common, *row.overrides, *extra, f"seed={seed}", f"hydra.run.dir={directory}",
                 *dashboard_arguments(study, row, seed, "fit")]
    resume = checkpoint_of(root, row, seed)
    if resume.is_file():
        arguments.append(f"ckpt_path={resume}")
    return arguments


def test_arguments(study: Study, row: Row, seed: int, root: Path, extra: list[str]) -> list[str]:
    directory = seed_directory(root, row.key, seed) / "test"
    trained = study.rows[row.evaluate].overrides if row.evaluate else ()
    return ["test", *study.common, *trained, *row.overrides, *extra, f"seed={seed}", f"hydra.run.dir={directory}",
            f"ckpt_path={checkpoint_of(root, row, seed)}", *dashboard_arguments(study, row, seed, "test")]


def threads_per_job(jobs: int) -> list[str]:
    """The intra-op thread count that keeps ``jobs`` trainings side by side from oversubscribing the cores (each
    would otherwise take one thread per core), as an override placed before the user's own."""
    return [] if jobs == 1 else [f"trainer.runtime.intra_op_threads={max(1, (os.cpu_count() or 1) // jobs)}"]


def run_study(
    study: Study,
    root: Path,
    extra: list[str] | None = None,
    *,
    seeds: Iterable[int] | None = None,
    rows: Iterable[str] | None = None,
    jobs: int = 1,
    echo: Callable[[str], None] = print,
) -> list[str]:
    """Fit and test every (seed, row) not finished yet, ``jobs`` runs at a time; returns the failed runs as
    "row/seed<k> ... (log)".

    Runs start in run order; a row that evaluates another row's checkpoint waits until that fit has ended. A
    failed fit leaves its row's test, and the rows that evaluate its checkpoint, for a later rerun; the other
    rows go on.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    extra = [*threads_per_job(jobs), *(extra or [])]
    failures: list[str] = []
    lock = StudyLock(root)
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    plan = run_order(study, seeds, rows)
    waiting = list(enumerate(plan, start=1))
    active: dict[tuple[int, str], tuple[int, RunningStep]] = {}  # (seed, row) -> (number, its running step)

    def say(number: int, seed: int, key: str, message: str) -> None:
        echo(f"[{number}/{len(plan)}] {key}/seed{seed}: {message}")

    def waits_for_a_fit(seed: int, key: str) -> bool:
        trained_row = study.rows[key].evaluate
        return trained_row is not None and ((seed, trained_row) in active or
                                            any(item == (seed, trained_row) for _, item in waiting))

    def start_test(number: int, seed: int, key: str) -> None:
        row, directory = study.rows[key], seed_directory(root, key, seed)
        trained_row = row.evaluate or key
        if not fit_finished(root, trained_row, seed):
            failures.append(f"{key}/seed{seed} test (the fit of {trained_row}/seed{seed} has not finished)")
            say(number, seed, key, f"not tested: the fit of {trained_row}/seed{seed} has not finished")
            return
        say(number, seed, key, f"testing (log {directory / 'test.log'})")
        active[(seed, key)] = (number, RunningStep(test_arguments(study, row, seed, root, extra), directory, "test", lock))

    def start(number: int, seed: int, key: str) -> None:
        row, directory = study.rows[key], seed_directory(root, key, seed)
        directory.mkdir(parents=True, exist_ok=True)
        if test_finished(root, key, seed):
            say(number, seed, key, "done, skipped")
        elif row.trained and not fit_finished(root, key, seed):
            resuming = checkpoint_of(root, row, seed).is_file()
            say(number, seed, key, f"{'resuming' if resuming else 'training'} (log {directory / 'fit.log'})")
            active[(seed, key)] = (number, RunningStep(fit_arguments(study, row, seed, root, extra), directory, "fit", lock))
        else:
            start_test(number, seed, key)

    def step_ended(number: int, seed: int, key: str, step: RunningStep, code: int) -> None:
        directory = seed_directory(root, key, seed)
        del active[(seed, key)]
        if step.stage == "fit":
            if code != 0 or not fit_finished(root, key, seed):
                failures.append(f"{key}/seed{seed} fit (exit {code}, see {directory / 'fit.log'})")
                say(number, seed, key, f"fit FAILED (exit {code}); see {directory / 'fit.log'}")
            else:
                start_test(number, seed, key)
        elif code != 0 or not test_finished(root, key, seed):
            failures.append(f"{key}/seed{seed} test (exit {code}, see {directory / 'test.log'})")
            say(number, seed, key, f"test FAILED (exit {code}); see {directory / 'test.log'}")
        else:
            say(number, seed, key, "done")

    try:
        record_invocation(root, study, ["lfplatform", *sys.argv[1:]])
        while waiting or active:
            ready = [entry for entry in waiting if not waits_for_a_fit(*entry[1])]
            if len(active) < jobs and ready:
                waiting.remove(ready[0])
                number, (seed, key) = ready[0]
                start(number, seed, key)
                continue
            for (seed, key), (number, step) in list(active.items()):
                code = step.poll()
                if code is not None:
                    step_ended(number, seed, key, step, code)
            time.sleep(POLL_SECONDS)
    finally:
        for _, step in active.values():
            step.stop()
        signal.signal(signal.SIGTERM, previous)
        lock.release()
    return failures


def start_in_background(arguments: list[str], root: Path) -> int:
    """Start ``lfplatform ablate ARGUMENTS`` detached from this terminal, its output appended to
    ``root/ablate.log``; returns its pid."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "ablate.log", "a", encoding="utf-8") as log:
        child = subprocess.Popen(PYTHON_CLI + ["ablate", *arguments], stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
    return child.pid
