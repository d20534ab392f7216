"""A study's finished rows as the paper's tables (mean +- std over seeds), the vehicle forecasts by motion and
per difficulty level, the checks of the study's orderings on each level, calibration plots (PNG) and the same
tables on the dashboard. The tables are built by
:mod:`lfplatform.metrics.results_table`.

The report is written between two marker lines of the target markdown file; text outside them (the
discussion) is kept when the report is regenerated.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from lfplatform.atomic_files import write_text_atomic
from lfplatform.evaluation.tables import read_results
from lfplatform.metrics.results_table import MISSING, Cell, markdown_table, mean_and_std, measurement, results_table
from lfplatform.study.definition import Ordering, Study, Table
from lfplatform.study.runner import seed_directory, test_finished

BEGIN = "<!-- lfplatform ablate: generated from here; edits up to the end marker are overwritten -->"
END = "<!-- lfplatform ablate: generated up to here -->"
DEFAULT_TIMES = (0.0, 1.0, 3.0)


def with_zero_motion_ratios(metrics: Mapping[str, float]) -> dict[str, float]:
    """``metrics`` plus, for every ``<...>/l2@<t>s/moving`` with its zero-motion reference, ``<...>/l2@<t>s/
    moving_vs_zero_motion``: the forecast's L2 as a fraction of holding the same matched boxes still. Rows with
    different detectors match different vehicles; the fraction compares them on what the forecast adds."""
    derived = dict(metrics)
    for name, value in metrics.items():
        reference = metrics.get(name.removesuffix("/moving") + "/zero_motion_moving") if name.endswith("/moving") else None
        if reference is not None and math.isfinite(float(value)) and float(reference) > 0:
            derived[name + "_vs_zero_motion"] = float(value) / float(reference)
    return derived


def collect(study: Study, root: Path) -> dict[str, list[dict[str, Any]]]:
    """Per row, one entry per tested seed: {"seed", "metrics" (results_test.json's), "timing"}."""
    results: dict[str, list[dict[str, Any]]] = {}
    for key in study.rows:
        entries = []
        for seed in study.seeds:
            if not test_finished(root, key, seed):
                continue
            directory = seed_directory(root, key, seed)
            payload = read_results(directory / "test" / "results_test.json")
            timing_path = directory / "timing.json"
            timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {}
            metrics = with_zero_motion_ratios(payload["metrics"])
            entries.append({"seed": seed, "metrics": metrics, "times": payload.get("times"), "timing": timing})
        results[key] = entries
    return results


def _values(entries: Sequence[Mapping[str, Any]], metric: str) -> list[float]:
    return [float(entry["metrics"].get(metric, math.nan)) for entry in entries]


def _seed_values(entries: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """{metric: its value per seed (NaN where a seed lacks it)} over every metric of the entries."""
    names = sorted({name for entry in entries for name in entry["metrics"]})
    return {name: _values(entries, name) for name in names}


def _summary(values: Sequence[float], scale: float, digits: int) -> str:
    mean, std, _ = mean_and_std(values)
    return measurement(mean, std, scale, digits).text


def table_markdown(table: Table, results: Mapping[str, Sequence[Mapping[str, Any]]], times: Sequence[float]) -> str:
    """One paper-format table: AP (%) and L2 (cm) at each horizon per class, mean ± std over the seeds."""
    iou = {name: 0.7 if name == "vehicle" else 0.5 for name in table.classes}
    rows = [(label, _seed_values(results.get(key, []))) for key, label in table.rows]
    built = results_table(rows, table.classes, times, iou, label="Experiment", class_label=str)
    seeds = [Cell(str(len(results.get(key, [])))) for key, _ in table.rows]
    return f"### {table.title}\n\n" + built.with_column("seeds", seeds).markdown(numbers_right=True)


def details_markdown(study: Study, results: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """Per row: the recall at which L2 was measured, calibration error, runtime and size."""
    header = ("Row", "vehicle recall at L2 (%)", "miscalibration", "fit (min)", "test (min)", "forward (ms / sample)",
              "parameters")
    rows = []
    for key, row in study.rows.items():
        entries = results.get(key, [])
        fit = [entry["timing"].get("fit_seconds", math.nan) for entry in entries]
        test = [entry["timing"].get("test_seconds", math.nan) for entry in entries]
        parameters = mean_and_std(_values(entries, "model/parameters"))[0]
        rows.append([
            row.label,
            _summary(_values(entries, "vehicle/recall"), 100.0, 0),
            _summary(_values(entries, "calibration/miscalibration"), 1.0, 3),
            _summary(fit, 1 / 60, 1) if row.trained else MISSING,
            _summary(test, 1 / 60, 1),
            _summary(_values(entries, "runtime/forward_ms_per_sample"), 1.0, 0),
            f"{parameters:,.0f}" if math.isfinite(parameters) else MISSING,
        ])
    return "### Run details (mean ± std over seeds)\n\n" + markdown_table(header, rows, numbers_right=True)


def ordering_verdict(ordering: Ordering, results: Mapping[str, Sequence[Mapping[str, Any]]]) -> tuple[str, str]:
    """(verdict, evidence) for one claim, compared seed by seed on the seeds both rows finished."""
    better = {entry["seed"]: float(entry["metrics"].get(ordering.metric, math.nan)) for entry in results.get(ordering.better, [])}
    worse = {entry["seed"]: float(entry["metrics"].get(ordering.metric, math.nan)) for entry in results.get(ordering.worse, [])}
    seeds = sorted(s for s in set(better) & set(worse) if math.isfinite(better[s]) and math.isfinite(worse[s]))
    if not seeds:
        return "not measured", "no seed where both rows have this metric"
    sign = 1.0 if ordering.higher_is_better else -1.0
    margins = np.asarray([sign * (better[s] - worse[s]) for s in seeds])  # > 0: the claim holds on that seed
    scale, unit = (100.0, "pp") if ordering.higher_is_better else (100.0, "% of zero motion" if ordering.is_ratio else "cm")
    mean, std, count = mean_and_std(list(margins))
    if (margins > 0).all():
        verdict = "holds" if count > 1 else "holds (1 seed)"
    elif (margins <= 0).all():
        verdict = "does not hold" if count > 1 else "does not hold (1 seed)"
    else:
        verdict = "mixed across seeds"
    per_seed = ", ".join(f"{m * scale:+.1f}" for m in margins)
    evidence = f"margin {measurement(mean, std, scale, 1).text} {unit} (per seed: {per_seed})"
    return verdict, evidence


LEVEL_PREFIX = re.compile(r"^(?!AP/)([A-Z][A-Z0-9_]*)/")  # LEVEL_2/AP/vehicle; AP/vehicle has no level


def levels_in(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """The difficulty levels the results have metrics for (``LEVEL_1``, ``LEVEL_2``), sorted; [] for results
    scored without levels."""
    return sorted({match.group(1) for entries in results.values() for entry in entries for name in entry["metrics"]
                   if (match := LEVEL_PREFIX.match(name))})


def _verdict_cell(ordering: Ordering, results) -> tuple[str, str]:
    verdict, evidence = ordering_verdict(ordering, results)
    return verdict, f"**{verdict}**" + ("" if verdict == "not measured" else f": {evidence}")


def orderings_markdown(study: Study, results: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """Every claim checked on each difficulty level (a claim whose metric names a level, on that level only),
    and how many claims hold on each."""
    levels = levels_in(results)
    columns = levels or ["Verdict"]
    rows, counts = [], {column: {} for column in columns}
    for ordering in study.orderings:
        claim = f"{study.rows[ordering.better].label} beats {study.rows[ordering.worse].label}"
        metric = ordering.metric.split("/", 1)[1] if ordering.level else ordering.metric
        cells = []
        for column in columns:
            if levels and ordering.level not in (None, column):
                cells.append(MISSING)
                continue
            verdict, cell = _verdict_cell(ordering.at_level(column) if levels else ordering, results)
            counts[column][verdict] = counts[column].get(verdict, 0) + 1
            cells.append(cell)
        rows.append([claim, metric, *cells])
    order = ("holds", "holds (1 seed)", "does not hold", "does not hold (1 seed)", "mixed across seeds", "not measured")
    tally = [f"{column}: " + ", ".join(f"{v} {counts[column][v]}" for v in order if v in counts[column])
             for column in columns]
    return ("### The orderings, checked\n\n"
            "The study file's claims (the paper's, and any of its own). Margin: how much the first row beats the "
            "second (positive: as claimed), paired by seed: "
            "mean ± std over the seeds both rows finished, then each seed's. A claim holds when it holds on every "
            "such seed." + (" Each claim is checked on every difficulty level." if levels else "") + "\n\n"
            + markdown_table(("Claim", "Metric", *columns), rows) + "\nClaims per verdict: " + "; ".join(tally)
            + ".\n")


def motion_markdown(study: Study, results: Mapping[str, Sequence[Mapping[str, Any]]], horizon: float) -> str:
    """Per row, the vehicle forecasts at ``horizon`` split by motion (headline level) with the zero-motion
    reference on the same pairs, and AP / recall / L2 per difficulty level; "" when no row has these metrics."""
    t = f"{float(horizon)}s"
    moving, zero, static = f"vehicle/l2@{t}/moving", f"vehicle/l2@{t}/zero_motion_moving", f"vehicle/l2@{t}/static"
    predicted, true = f"vehicle/displacement@{t}/moving_pred", f"vehicle/displacement@{t}/moving_true"
    levels = levels_in(results)
    header = ["Row", "moving L2 (cm)", "zero motion, same pairs (cm)", "ratio", "moving displacement pred / true (m)",
              "parked L2 (cm)"]
    for level in levels:
        header += [f"{level} AP (%)", f"{level} recall (%)", f"{level} L2 (cm)"]
    rows, measured = [], False
    for key, row in study.rows.items():
        entries = results.get(key, [])
        ratios = _values(entries, moving + "_vs_zero_motion")
        cells = [row.label, _summary(_values(entries, moving), 100.0, 0), _summary(_values(entries, zero), 100.0, 0),
                 _summary(ratios, 1.0, 2),
                 f"{_summary(_values(entries, predicted), 1.0, 1)} / {_summary(_values(entries, true), 1.0, 1)}",
                 _summary(_values(entries, static), 100.0, 0)]
        for level in levels:
            cells += [_summary(_values(entries, f"{level}/AP/vehicle"), 100.0, 1),
                      _summary(_values(entries, f"{level}/vehicle/recall"), 100.0, 0),
                      _summary(_values(entries, f"{level}/vehicle/l2@{t}"), 100.0, 0)]
        measured |= cells[1] != MISSING
        rows.append(cells)
    if not measured:
        return ""
    return (f"### Vehicle forecasts at {float(horizon)} s by motion, and per difficulty level (mean ± std over seeds)\n\n"
            "Moving: ground-truth displacement of at least 1 m over the horizon; the zero-motion reference holds each "
            "row's own matched t = 0 boxes still; ratio: moving L2 / zero motion per seed. Motion columns on the "
            "headline level.\n\n" + markdown_table(header, rows, numbers_right=True))


def _calibration_png(study: Study, root: Path, key: str, target: Path) -> Path | None:
    import matplotlib.image

    from lfplatform.evaluation.calibration_file import read_calibration
    from lfplatform.evaluation.figures import calibration_figure

    for seed in study.seeds:
        path = seed_directory(root, key, seed) / "test" / "calibration_test.json"
        if path.is_file():
            calibration = read_calibration(path)
            image = calibration_figure(calibration, time_step=calibration.pop("time_step"))
            matplotlib.image.imsave(target, image)
            return target
    return None


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def mean_rows(table: Table, results: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, dict[str, float]]:
    """{label: {metric: mean over seeds}} of a table, as the dashboards' results tables take them."""
    return {label: {name: mean_and_std(values)[0] for name, values in _seed_values(results.get(key, [])).items()}
            for key, label in table.rows}


def log_to_dashboard(study: Study, results, root: Path, logger_name: str, times: Sequence[float],
                     images: Mapping[str, Path]) -> int:
    """Log every table (means) and calibration plot to a run ``<root>/report`` of ``logger_name``'s dashboard;
    returns how many tables the dashboards took (0 for logger=csv, which takes none)."""
    import matplotlib.image
    from omegaconf import OmegaConf

    from lfplatform import configs_dir
    from lfplatform.evaluation.figures import send_image
    from lfplatform.evaluation.tables import log_results_table
    from lfplatform.training.commands import build_loggers

    logger_cfg = OmegaConf.load(Path(configs_dir()) / "logger" / f"{logger_name}.yaml")
    directory = root / "report"
    directory.mkdir(parents=True, exist_ok=True)
    loggers = build_loggers(OmegaConf.create({"logger": logger_cfg}), directory)
    sent = 0
    for number, table in enumerate(study.tables, start=1):
        rows = {label: values for label, values in mean_rows(table, results).items() if values}
        if rows:
            sent += log_results_table(loggers, f"study_table{number}", rows, table.classes, times)
    for key, path in images.items():
        send_image(loggers, f"study/calibration_{key}", (matplotlib.image.imread(path)[..., :3] * 255).astype(np.uint8),
                   step=0, caption=study.rows[key].label)
    for logger in loggers:
        logger.finalize("success")
    return sent


def report_markdown(study: Study, results, times: Sequence[float], images: Mapping[str, Path],
                    target: Path, provenance: Mapping[str, Any]) -> str:
    done = sum(len(entries) for entries in results.values())
    total = len(study.rows) * len(study.seeds)
    parts = [
        BEGIN,
        "",
        f"Study `{study.name}` ({study.source}): {done} of {total} row runs finished "
        f"(rows x seeds {', '.join(map(str, study.seeds))}). Test split; AP in %, L2 in cm.",
        "",
    ]
    latest = (provenance.get("invocations") or [{}])[-1]
    if latest:
        parts += [
            f"- Command: `{' '.join(latest.get('command', []))}`",
            f"- Commit: `{latest.get('commit', 'unknown')}`; started {latest.get('started', '?')} on "
            f"{latest.get('cpus', '?')} CPUs",
            f"- Common overrides: `{' '.join(study.common)}`",
            "",
        ]
    fit_total = sum(e["timing"].get("fit_seconds", 0.0) for entries in results.values() for e in entries)
    test_total = sum(e["timing"].get("test_seconds", 0.0) for entries in results.values() for e in entries)
    parts += [f"Compute of the finished runs: {fit_total / 60:.1f} min of training (data generation included) and "
              f"{test_total / 60:.1f} min of testing, {(fit_total + test_total) / 60:.1f} min in all.", ""]
    parts += [table_markdown(table, results, times) for table in study.tables]
    motion = motion_markdown(study, results, times[-1])
    if motion:
        parts.append(motion)
    parts.append(details_markdown(study, results))
    if study.orderings:
        parts.append(orderings_markdown(study, results))
    for key, path in images.items():
        relative = Path(path).resolve().relative_to(target.parent.resolve())
        parts += [f"### Calibration: {study.rows[key].label} (first seed)", "", f"![calibration of {key}]({relative})", ""]
    parts.append(END)
    return "\n".join(parts) + "\n"


def write_report(study: Study, root: Path, target: Path, *, logger: str | None = None) -> tuple[Path, int]:
    """Write the generated report into ``target`` (between the markers; a new file gets a heading), the
    calibration PNGs beside it, and, with ``logger``, the same tables on that dashboard.

    Returns:
        (target, how many dashboard tables were logged).
    """
    results = collect(study, root)
    times = next((tuple(e["times"]) for entries in results.values() for e in entries if e.get("times")), DEFAULT_TIMES)
    target.parent.mkdir(parents=True, exist_ok=True)
    images = {}
    for key in study.calibration:
        png = _calibration_png(study, root, key, target.parent / f"{target.stem}_calibration_{_slug(key)}.png")
        if png is not None:
            images[key] = png
    provenance_path = root / "study.json"
    provenance = json.loads(provenance_path.read_text()) if provenance_path.is_file() else {}
    block = report_markdown(study, results, times, images, target, provenance)
    existing = target.read_text(encoding="utf-8") if target.is_file() else ""
    if BEGIN in existing and END in existing:
        head, rest = existing.split(BEGIN, 1)
        text = head + block.rstrip("\n") + rest.split(END, 1)[1]
    elif existing:
        text = existing.rstrip("\n") + "\n\n" + block
    else:
        text = f"# Results: study `{study.name}`\n\n" + block
    write_text_atomic(target, text)
    dashboards = log_to_dashboard(study, results, root, logger, times, images) if logger else 0
    return target, dashboards
