"""A study file: which rows (model variants) to train and test, over which seeds, and how to tabulate them.

Format (YAML; the shipped studies are in ``lfplatform/study/definitions/``)::

    name: simbench
    seeds: [0, 1]
    common: [data=simbench, ...]          # overrides of every fit and test
    rows:
      proposed: {label: Proposed Method}                      # trained with the defaults
      early_fusion: {label: Early Fusion, overrides: [+fusion=early]}
      zero_motion: {label: ..., evaluate: proposed, overrides: [evaluation.forecast=zero_motion]}
    tables:
      - {title: ..., rows: [early_fusion, {proposed: Proposed}], classes: [vehicle]}
    calibration: [proposed]
    orderings: [{better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s}]

A row with ``evaluate: OTHER`` trains nothing: it tests OTHER's checkpoint with its own overrides.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

DEFINITIONS = Path(__file__).resolve().parent / "definitions"
# [<LEVEL>/]AP/<class> or [<LEVEL>/]<class>/l2@<seconds>s[/moving|/static|/moving_vs_zero_motion]; no level
# prefix: the headline level. moving_vs_zero_motion is derived by the report (moving L2 / the zero-motion L2 on the
# same pairs).
ORDERING_METRIC = re.compile(
    r"^([A-Z][A-Z0-9_]*/)?(AP/[a-z_]+|[a-z_]+/l2@\d+\.\d+s(/moving|/static|/moving_vs_zero_motion)?)$")


class StudyDefinitionError(ValueError):
    """A study file that cannot be run; the message names the file and the fix."""


@dataclass(frozen=True)
class Row:
    """One model variant. ``evaluate`` names the trained row whose checkpoint it tests (None: trained itself)."""

    key: str
    label: str
    overrides: tuple[str, ...] = ()
    evaluate: str | None = None

    @property
    def trained(self) -> bool:
        return self.evaluate is None


@dataclass(frozen=True)
class Table:
    """One results table: rows as (row key, label shown), the classes whose AP / L2 columns it has."""

    title: str
    rows: tuple[tuple[str, str], ...]
    classes: tuple[str, ...]


@dataclass(frozen=True)
class Ordering:
    """A claim of the paper: row ``better`` beats row ``worse`` on ``metric`` (lower L2, higher AP)."""

    better: str
    worse: str
    metric: str

    @property
    def higher_is_better(self) -> bool:
        return "/AP/" in f"/{self.metric}"  # AP/<class> or <LEVEL>/AP/<class>

    @property
    def is_ratio(self) -> bool:
        return self.metric.endswith("/moving_vs_zero_motion")

    @property
    def level(self) -> str | None:
        """The difficulty level the metric names (``LEVEL_2/AP/vehicle`` -> LEVEL_2); None: the headline level."""
        match = ORDERING_METRIC.match(self.metric)
        return match.group(1).rstrip("/") if match and match.group(1) else None

    def at_level(self, level: str) -> Ordering:
        """The same claim on difficulty level ``level`` (a metric that names its level already stays as it is)."""
        return self if self.level is not None else Ordering(self.better, self.worse, f"{level}/{self.metric}")


@dataclass(frozen=True)
class Study:
    name: str
    seeds: tuple[int, ...]
    common: tuple[str, ...]
    rows: dict[str, Row]
    tables: tuple[Table, ...] = ()
    calibration: tuple[str, ...] = ()
    orderings: tuple[Ordering, ...] = field(default_factory=tuple)
    source: str = ""

    def row(self, key: str) -> Row:
        return self.rows[key]


def available_studies() -> list[str]:
    return sorted(p.stem for p in DEFINITIONS.glob("*.yaml"))


def study_path(name_or_path: str) -> Path:
    """A shipped study by name (``simbench``), or a path to a study file."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml"):
        if not candidate.is_file():
            raise StudyDefinitionError(f"study file {candidate} does not exist")
        return candidate
    shipped = DEFINITIONS / f"{name_or_path}.yaml"
    if not shipped.is_file():
        raise StudyDefinitionError(
            f"unknown study '{name_or_path}'; available: {', '.join(available_studies())} (or a path to a .yaml)"
        )
    return shipped


def _strings(value: Any, what: str, where: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(item, str) for item in value):
        raise StudyDefinitionError(f"{where}: {what} must be a list of strings, got {value!r}")
    return tuple(value)


def _table(entry: Any, rows: dict[str, Row], where: str) -> Table:
    if not isinstance(entry, dict) or set(entry) - {"title", "rows", "classes"} or not isinstance(entry.get("rows"), list):
        raise StudyDefinitionError(f"{where}: a table is {{title, rows: [...], classes: [...]}}, got {entry!r}")
    table_rows = []
    for item in entry["rows"]:
        if isinstance(item, dict) and len(item) != 1:
            raise StudyDefinitionError(f"{where}: a table row is a row key or {{row key: label}}, got {item!r}")
        key, label = next(iter(item.items())) if isinstance(item, dict) else (item, None)
        if not isinstance(key, str) or key not in rows:
            raise StudyDefinitionError(f"{where}: table '{entry.get('title')}' names unknown row '{key}'")
        table_rows.append((key, str(label) if label else rows[key].label))
    classes = _strings(entry.get("classes", ["vehicle"]), "classes", where)
    return Table(str(entry.get("title", "")), tuple(table_rows), classes)


def load_study(name_or_path: str) -> Study:
    """Read and check a study file (see the module doc for the format)."""
    path = study_path(name_or_path)
    where = str(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise StudyDefinitionError(f"cannot read study {where}: {err}".replace("\n", " ")) from None
    if not isinstance(raw, dict):
        raise StudyDefinitionError(f"{where}: a study file is a mapping with name, seeds, common, rows")
    unknown = set(raw) - {"name", "seeds", "common", "rows", "tables", "calibration", "orderings"}
    if unknown:
        raise StudyDefinitionError(f"{where}: unknown keys {sorted(unknown)}")
    seeds = raw.get("seeds", [0])
    if (not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds)
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)):
        raise StudyDefinitionError(f"{where}: seeds must be a non-empty list of distinct integers, got {seeds!r}")
    if not isinstance(raw.get("rows"), dict) or not raw["rows"]:
        raise StudyDefinitionError(f"{where}: rows must map row keys to {{label, overrides, evaluate}}")
    rows: dict[str, Row] = {}
    for key, spec in raw["rows"].items():
        spec = spec or {}
        if not isinstance(spec, dict) or set(spec) - {"label", "overrides", "evaluate"}:
            raise StudyDefinitionError(f"{where}: row '{key}' may have label, overrides and evaluate, got {spec!r}")
        if not str(key).replace("_", "").replace("-", "").isalnum():
            raise StudyDefinitionError(f"{where}: row key '{key}' must be letters, digits, '_' or '-' (it names a folder)")
        evaluate = spec.get("evaluate")
        if evaluate is not None and not isinstance(evaluate, str):
            raise StudyDefinitionError(f"{where}: row '{key}': evaluate names one trained row, got {evaluate!r}")
        rows[str(key)] = Row(str(key), str(spec.get("label", key)), _strings(spec.get("overrides"), "overrides", where),
                             evaluate)
    for row in rows.values():
        if row.evaluate is not None and (row.evaluate not in rows or not rows[row.evaluate].trained):
            raise StudyDefinitionError(f"{where}: row '{row.key}' evaluates '{row.evaluate}', which is not a trained row")
    calibration = _strings(raw.get("calibration"), "calibration", where)
    orderings = []
    for entry in raw.get("orderings") or []:
        if not isinstance(entry, dict) or set(entry) != {"better", "worse", "metric"}:
            raise StudyDefinitionError(f"{where}: each ordering is {{better, worse, metric}}, got {entry!r}")
        if not ORDERING_METRIC.match(str(entry["metric"])):
            raise StudyDefinitionError(
                f"{where}: ordering metric {entry['metric']!r} is not [LEVEL/]AP/<class> or [LEVEL/]<class>/l2@<seconds>s[/moving|/static|/moving_vs_zero_motion] (e.g. vehicle/l2@3.0s/moving)"
            )
        orderings.append(Ordering(str(entry["better"]), str(entry["worse"]), str(entry["metric"])))
    for key in list(calibration) + [o.better for o in orderings] + [o.worse for o in orderings]:
        if key not in rows:
            raise StudyDefinitionError(f"{where}: unknown row '{key}' in calibration or orderings")
    return Study(
        name=str(raw.get("name", path.stem)),
        seeds=tuple(seeds),
        common=_strings(raw.get("common"), "common", where),
        rows=rows,
        tables=tuple(_table(entry, rows, where) for entry in raw.get("tables") or []),
        calibration=calibration,
        orderings=tuple(orderings),
        source=where,
    )
