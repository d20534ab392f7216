"""Learning curves of one run from its ``csv/metrics.csv``: the figures the training recipe is judged by.

    python -m lfplatform.study.curves outputs/<run> [--out curves.png] [--json curves.json]
    python -m lfplatform.study.curves RUN_A RUN_B ... --labels a,b,... --out compare.png


Panels: LEVEL_1 vehicle AP; L2 at 3 s on moving vehicles against the zero-motion reference on the same pairs;
predicted vs true 3 s displacement on moving and on static vehicles; the t = 0 box errors of the matched vehicles
(centre, signed length and width, heading); corner miscalibration; the classifier's pixel precision and
recall; the slope of the pixels' predicted on their true t = 0 centre offsets (radial and tangential: 1 when
each pixel knows where on its object it lies); the gradient norm each loss term sends to the shared layers; and
the training loss terms. Validation points are where the run validated; ``--json`` writes the same series as numbers. With several
runs, each panel shows every run's validation series (one colour per run, one line style per metric), so that
recipes can be compared step by step on the validation split.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Sequence

PANELS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("AP at 0.7 IoU, LEVEL_1 vehicles", ("val/AP/vehicle", "val/LEVEL_2/AP/vehicle")),
    ("L2 at 3 s on moving vehicles (m)", ("val/vehicle/l2@3.0s/moving", "val/vehicle/l2@3.0s/zero_motion_moving")),
    ("3 s displacement (m)", ("val/vehicle/displacement@3.0s/moving_pred", "val/vehicle/displacement@3.0s/moving_true",
                              "val/vehicle/displacement@3.0s/static_pred")),
    ("t = 0 box errors of matched vehicles", ("val/vehicle/l2@0.0s", "val/vehicle/box_error/length",
                                               "val/vehicle/box_error/width")),
    ("heading error of matched vehicles (deg)", ("val/vehicle/box_error/heading_deg",)),
    ("corner miscalibration", ("val/calibration/miscalibration_along", "val/calibration/miscalibration_cross")),
    ("pixel classifier (p >= 0.5)", ("val/pixels/precision", "val/pixels/recall")),
    ("pixels' centre offsets, slope of predicted on true", ("val/pixels/centre_offset_slope_radial",
                                                           "val/pixels/centre_offset_slope_tangential")),
    ("gradient norm on the shared layers", ("train/grad_norm_shared_cls", "train/grad_norm_shared_reg",
                                            "train/grad_norm_shared_heading")),
    ("loss", ("train/loss_cls", "train/loss_reg", "train/loss_heading", "val/loss")),
)


class CurvesError(ValueError):
    """A run folder without the metrics file the curves are read from."""


def read_series(metrics_csv: Path) -> dict[str, list[tuple[int, float]]]:
    """name -> [(step, value)] of every finite value in a Lightning CSVLogger file."""
    if not metrics_csv.is_file():
        raise CurvesError(f"{metrics_csv} not found; pass a run directory of lfplatform fit (it has csv/metrics.csv)")
    series: dict[str, list[tuple[int, float]]] = {}
    with open(metrics_csv, newline="") as stream:
        for row in csv.DictReader(stream):
            step = int(float(row.get("step") or 0))
            for name, text in row.items():
                if name in ("step", "epoch") or not text:
                    continue
                value = float(text)
                if math.isfinite(value):
                    series.setdefault(name, []).append((step, value))
    return series


def plot_curves(series: dict[str, list[tuple[int, float]]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = (len(PANELS) + 1) // 2
    fig, axes = plt.subplots(2, columns, figsize=(4 * columns, 6.5), squeeze=False)
    for ax, (panel, names) in zip(axes.flat, PANELS):
        for name in names:
            points = series.get(name, [])
            if points:
                steps, values = zip(*points)
                ax.plot(steps, values, marker="o" if name.startswith("val/") else None, ms=3, lw=1.2,
                        label=name.removeprefix("val/").removeprefix("train/"))
        ax.set_title(panel, fontsize=9)
        ax.set_xlabel("optimiser step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    for ax in axes.flat[len(PANELS):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_comparison(runs: dict[str, dict[str, list[tuple[int, float]]]], path: Path) -> None:
    """The validation panels of several runs, label -> series, in one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(panel, [n for n in names if n.startswith("val/")]) for panel, names in PANELS]
    panels = [(panel, names) for panel, names in panels if names]
    columns = (len(panels) + 1) // 2
    fig, axes = plt.subplots(2, columns, figsize=(4.5 * columns, 7), squeeze=False)
    styles = ("-", "--", ":")
    for ax, (panel, names) in zip(axes.flat, panels):
        for colour, (label, series) in enumerate(runs.items()):
            for style, name in zip(styles, names):
                points = series.get(name, [])
                if points:
                    steps, values = zip(*points)
                    ax.plot(steps, values, style, marker="o", ms=3, lw=1.2, color=f"C{colour}",
                            label=f"{label}: {name.removeprefix('val/')}")
        ax.set_title(panel, fontsize=9)
        ax.set_xlabel("optimiser step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=5)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lfplatform.study.curves", description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+", metavar="run", help="run directories (outputs/<run>)")
    parser.add_argument("--labels", help="comma-separated names of the runs in the figure (default: folder names)")
    parser.add_argument("--out", type=Path, help="PNG to write (default: <run>/curves.png; needed for several runs)")
    parser.add_argument("--json", type=Path, help="also write the panels' series as JSON (label -> series with several runs)")
    args = parser.parse_args(argv)
    labels = args.labels.split(",") if args.labels else [run.name for run in args.runs]
    if len(labels) != len(args.runs):
        parser.error(f"--labels names {len(labels)} runs but {len(args.runs)} were given")
    if len(args.runs) > 1 and args.out is None:
        parser.error("several runs need --out for the comparison figure")
    wanted = {name for _, names in PANELS for name in names}
    runs = {label: read_series(run / "csv" / "metrics.csv") for label, run in zip(labels, args.runs)}
    if len(runs) == 1:
        (series,) = runs.values()
        plot_curves(series, args.out or args.runs[0] / "curves.png", f"run {args.runs[0].name}")
        dumped = {k: v for k, v in series.items() if k in wanted}
    else:
        plot_comparison(runs, args.out)
        dumped = {label: {k: v for k, v in series.items() if k in wanted} for label, series in runs.items()}
    if args.json:
        args.json.write_text(json.dumps(dumped, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
