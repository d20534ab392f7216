"""``lfplatform ablate``: run a study's rows (resumable, optionally in the background) and write its report."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from lfplatform import configs_dir
from lfplatform.errors import print_traceback_if_verbose
from lfplatform.evaluation.tables import ResultsInputError
from lfplatform.study.definition import StudyDefinitionError, available_studies, load_study

DESCRIPTION = """\
Train and test every row of a study (default: the paper's ablations on data=simbench), then write the
paper-style tables, the orderings check and calibration plots to a markdown report and the dashboard.
Finished runs are never rerun: run the same command again to resume a stopped study.
Anything after the options is a Hydra override passed to every fit and test (e.g. logger=wandb)."""


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfplatform ablate", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", default="simbench",
                   help=f"a shipped study ({', '.join(available_studies())}) or a study .yaml (default: simbench)")
    p.add_argument("--output", type=Path, default=None, help="study folder (default: outputs/study/<study name>)")
    p.add_argument("--report-to", type=Path, default=None, help="markdown report (default: <output>/results.md)")
    p.add_argument("--seeds", default=None, help="comma-separated subset of the study's seeds")
    p.add_argument("--rows", default=None, help="comma-separated subset of the study's rows")
    p.add_argument("--jobs", type=int, default=1,
                   help="runs trained side by side (default 1); with more, each gets cores/jobs intra-op threads "
                        "(trainer.runtime.intra_op_threads, unless you set it)")
    p.add_argument("--background", action="store_true",
                   help="start detached; output goes to <output>/ablate.log (rerun without it to resume in front)")
    p.add_argument("--status", action="store_true", help="list every run's state and exit")
    p.add_argument("--report-only", action="store_true", help="write the report from the finished runs and exit")
    p.add_argument("overrides", nargs="*", help="Hydra overrides added to every fit and test")
    return p


def _subset(text: str | None, allowed, what: str, convert=str):
    if text is None:
        return None
    try:
        chosen = [convert(item) for item in text.split(",") if item]
    except ValueError:
        raise StudyDefinitionError(f"--{what} takes a comma-separated list, got {text!r}") from None
    unknown = [item for item in chosen if item not in allowed]
    if unknown or not chosen:
        raise StudyDefinitionError(f"--{what}: {unknown or text!r} not in the study; available: {', '.join(map(str, allowed))}")
    return chosen


def _foreground_arguments(args: argparse.Namespace, root: Path, report: Path) -> list[str]:
    """The options of this command for the detached runner, with the folders resolved (each option once: the
    runner records them in study.json)."""
    study = str(Path(args.study).resolve()) if args.study.endswith((".yaml", ".yml")) else args.study
    arguments = ["--study", study, "--output", str(root), "--report-to", str(report), "--jobs", str(args.jobs)]
    for option, value in (("--seeds", args.seeds), ("--rows", args.rows)):
        if value is not None:
            arguments += [option, value]
    return arguments + (["--report-only"] if args.report_only else []) + list(args.overrides)


def _work_left_line(left, jobs: int) -> str:
    """``--status``'s last line: the fits and tests left and, once some have finished, about how long they take."""
    if not left.fits and not left.tests:
        return "left: nothing; every run is done"
    text = f"left: {left.fits:.1f} fits and {left.tests} tests"
    if not math.isfinite(left.seconds):
        return text + " (no finished fit and test yet to time them by)"
    text += f", about {_duration(left.seconds)} of run time at the finished runs' mean"
    return text + (f" (about {_duration(left.seconds / jobs)} with --jobs {jobs}, as last run)" if jobs > 1 else "")


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def _logger_choice(study_common: tuple[str, ...], overrides: list[str]) -> str:
    choice = "wandb"
    for item in (*study_common, *overrides):
        if item.startswith("logger="):
            choice = item.split("=", 1)[1]
    return choice


def main(argv: list[str]) -> int:
    from lfplatform.study.report import write_report
    from lfplatform.study.runner import (StudyBusyError, fit_progress, lock_holder, recorded_jobs, run_study,
                                         start_in_background, study_status, work_left)

    args = parser().parse_args(argv)
    try:
        study = load_study(args.study)
        seeds = _subset(args.seeds, study.seeds, "seeds", int)
        rows = _subset(args.rows, list(study.rows), "rows")
        if args.jobs < 1:
            raise StudyDefinitionError(f"--jobs must be a whole number >= 1, got {args.jobs}")
        for row in rows or []:
            evaluated = study.rows[row].evaluate
            if evaluated and evaluated not in rows:
                raise StudyDefinitionError(f"--rows: '{row}' tests the checkpoint of '{evaluated}'; include it too")
        root = (args.output or Path("outputs") / "study" / study.name).resolve()
        report = (args.report_to or root / "results.md").resolve()
        if args.status:
            holder = lock_holder(root)
            print(f"runner pid {holder or '?'} is working on {root} (log {root / 'ablate.log'})"
                  if holder is not None else f"no runner is working on {root}")
            for key, seed, state in study_status(study, root):
                progress = fit_progress(root, key, seed) if state in ("pending", "partial") else None
                print(f"{key}/seed{seed}: {state}" + (f" (fit log: {progress})" if progress else ""))
            print(_work_left_line(work_left(study, root), recorded_jobs(root)))
            return 0
        logger = _logger_choice(study.common, args.overrides)
        if not (Path(configs_dir()) / "logger" / f"{logger}.yaml").is_file():
            raise StudyDefinitionError(f"unknown logger '{logger}'; use logger=wandb, tensorboard or csv")
        if args.background:
            holder = lock_holder(root)
            if holder is not None:
                raise StudyBusyError(f"a runner (pid {holder}) is already working on {root}; see `tail -f {root / 'ablate.log'}`")
            pid = start_in_background(_foreground_arguments(args, root, report), root)
            print(f"lfplatform ablate: study '{study.name}' started in the background (pid {pid}); "
                  f"follow it with `tail -f {root / 'ablate.log'}`, check it with `lfplatform ablate --status"
                  f"{'' if args.study == 'simbench' else ' --study ' + args.study} --output {root}`")
            return 0
        failures = [] if args.report_only else run_study(study, root, args.overrides, seeds=seeds, rows=rows,
                                                                 jobs=args.jobs)
        path, dashboards = write_report(study, root, report, logger=logger)
        print(f"report written to {path}; its tables went to {dashboards} dashboard(s) of logger={logger} "
              f"in {root / 'report'}", flush=True)
        if failures:
            print("lfplatform ablate: error: these runs failed (rerun to retry them): " + "; ".join(failures), file=sys.stderr)
            return 1
        return 0
    except BrokenPipeError:
        raise  # the reader of the output went away: lfplatform.cli stops quietly
    except (StudyDefinitionError, StudyBusyError, ResultsInputError, ValueError, OSError) as err:
        print_traceback_if_verbose()
        print(f"lfplatform ablate: error: {err}".replace("\n", " "), file=sys.stderr)
        return 2
