"""What each CLI command does with a composed config: build data, model and trainer, then run."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import logging
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from lfplatform.atomic_files import write_text_atomic
from lfplatform.errors import CheckpointError, UserError
from lfplatform.json_values import strict_json

log = logging.getLogger("lfplatform")


class ConfigValueError(UserError, ValueError):
    """An invalid value in the composed config; printed as one line by the CLI."""


def _container(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def run_directory() -> Path:
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


def find_last_checkpoint(output_root: Path) -> Path:
    """The newest ``checkpoints/last.ckpt`` of any run below ``output_root`` (``ckpt_path=last``)."""
    candidates = sorted(output_root.glob("**/checkpoints/last.ckpt"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        raise ConfigValueError(f"ckpt_path=last: no run with checkpoints/last.ckpt under {output_root}; train first")
    return candidates[-1]


def resolve_checkpoint(cfg: DictConfig) -> Path | None:
    if cfg.ckpt_path in (None, ""):
        return None
    if cfg.ckpt_path == "last":
        return find_last_checkpoint(Path(cfg.output_root))
    path = Path(str(cfg.ckpt_path)).expanduser()
    if not path.is_file():
        raise ConfigValueError(f"ckpt_path={cfg.ckpt_path}: no such checkpoint file")
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    """An lfplatform checkpoint, read with ``torch.load(weights_only=True)``: tensors and plain containers only,
    so a file carrying a pickled object (code that would run on load) is refused before anything of it runs.

    Raises :class:`~lfplatform.errors.CheckpointError` naming the file and the reason when it is unreadable,
    holds objects other than tensors and plain containers, or is not an lfplatform checkpoint.
    """
    where = f"ckpt_path={path}"
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)|global: ([\w.]+)", str(exc))
        if "Weights only load failed" not in str(exc) or not (found or re.search(r"REDUCE|BUILD|global", str(exc))):
            reason = re.search(r"WeightsUnpickler error:\s*(.+)", str(exc))
            raise CheckpointError(
                f"{where} is not a readable PyTorch checkpoint ({reason[1].strip() if reason else one_line_reason(exc)}); "
                "it may be truncated or another kind of file"
            ) from exc
        culprit = next((g for g in found.groups() if g), "") if found else ""
        raise CheckpointError(
            f"{where} refused: it holds pickled Python objects{f' ({culprit})' if culprit else ''}, which could run "
            "code when loaded; lfplatform reads checkpoints as tensors and plain containers only, so use one "
            "that `lfplatform fit` wrote"
        ) from exc
    except (EOFError, KeyError, RuntimeError, ValueError, zipfile.BadZipFile, OSError) as exc:
        raise CheckpointError(
            f"{where} is not a readable PyTorch checkpoint ({one_line_reason(exc)}); it may be truncated or another "
            "kind of file"
        ) from exc
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
        raise CheckpointError(f"{where} is not an lfplatform checkpoint (no state_dict); use one that `lfplatform fit` wrote")
    config = checkpoint.get("hyper_parameters", {}).get("config", {}) if isinstance(checkpoint.get("hyper_parameters"), dict) else None
    if not isinstance(config, dict):
        raise CheckpointError(f"{where} is not an lfplatform checkpoint (no run config); use one that `lfplatform fit` wrote")
    return checkpoint


def one_line_reason(exc: BaseException) -> str:
    if isinstance(exc, EOFError):
        return "the file ends early: empty or truncated"
    if isinstance(exc, KeyError):
        return "not a file written by torch.save"
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _checkpoint_config(checkpoint: dict[str, Any]) -> dict[str, Any]:
    return checkpoint.get("hyper_parameters", {}).get("config", {})


NETWORK_GROUPS = ("fusion", "curriculum", "head")


def group_chosen(overrides: list[str], group: str) -> bool:
    """Whether command-line overrides choose ``group`` (``fusion=early``; ``fusion.channels=8`` does not)."""
    return any(item.lstrip("+").split("=", 1)[0] == group for item in overrides)


def postprocess_chosen(overrides: list[str], postprocess: dict[str, Any]) -> set[str]:
    """The keys of ``postprocess`` (the composed ``model.postprocess``) that command-line overrides set:
    ``model.postprocess.score=localised`` -> ``{"score"}``; all of them for ``model.postprocess={...}``."""
    chosen = set()
    for item in overrides:
        key = item.lstrip("+~").split("=", 1)[0]
        if key == "model.postprocess":
            return set(postprocess)
        if key.startswith("model.postprocess.") and key.split(".")[2] in postprocess:
            chosen.add(key.split(".")[2])
    return chosen


def data_chosen(overrides: list[str]) -> bool:
    """Whether command-line overrides choose the data (``data=...``, ``data.x=...``, ``experiment=...``)."""
    keys = (item.lstrip("+~").split("=", 1)[0] for item in overrides)
    return any(key.split(".", 1)[0].split("/", 1)[0] in ("data", "experiment") for key in keys)


def describe_data(data_cfg: dict[str, Any]) -> str:
    """``simulator (seed 2026, 24/4/8 scenes), sensor small256`` or ``mcap at /logs, sensor hdl32e``."""
    source = data_cfg.get("source") or {}
    sensor = data_cfg.get("sensor")
    sensor = sensor if isinstance(sensor, str) else (sensor or {}).get("name", "custom")
    if source.get("name") == "simulator":
        counts = source.get("num_scenes") or {}
        what = f"simulator (seed {source.get('seed')}, {'/'.join(str(counts.get(s)) for s in ('train', 'val', 'test'))} scenes)"
    else:
        what = f"{source.get('name')} at {source.get('root')}"
    return f"{what}, sensor {sensor}"


# Data settings that belong to the machine, not to the dataset: kept from the command line's config.
_MACHINE_DATA_KEYS = ("num_workers",)


def model_config_for(cfg: DictConfig, checkpoint: dict[str, Any] | None, command: str,
                     overrides: list[str] | None = None) -> DictConfig:
    """For evaluation commands the architecture comes from the checkpoint: the network groups the command line
    does not choose (no ``fusion=``/``curriculum=``/``head=`` override: the defaults list's choice) and the model,
    except the decoding keys the command line sets (``model.postprocess.score=localised``). So does the data: the
    checkpoint's whole data config when the command line chooses none (``overrides`` holds no ``data``/
    ``experiment`` override; the cache folder and loader workers stay this machine's), else the command line's
    data with the checkpoint's sensor and sweep layout. Which data is evaluated is logged either way."""
    if checkpoint is None or command == "fit":
        return cfg
    stored = _checkpoint_config(checkpoint)
    if not stored:
        return cfg
    merged = OmegaConf.to_container(cfg, resolve=True)
    for group in NETWORK_GROUPS:
        if not group_chosen(overrides or [], group) or group not in merged:
            merged[group] = stored.get(group, merged.get(group))
    current_postprocess = merged["model"].get("postprocess") or {}
    chosen_postprocess = postprocess_chosen(overrides or [], current_postprocess)
    merged["model"] = stored.get("model", merged["model"])
    if chosen_postprocess:  # decoding is an evaluation choice: the command line's wins over the checkpoint's
        merged["model"].setdefault("postprocess", {}).update(
            {key: current_postprocess[key] for key in chosen_postprocess})
    stored_data = stored.get("data") if isinstance(stored.get("data"), dict) else {}
    if stored_data and not data_chosen(overrides or []):
        data = json.loads(json.dumps(stored_data))
        current = merged["data"]
        for key in _MACHINE_DATA_KEYS:
            if key in current:
                data[key] = current[key]
        if isinstance(data.get("source"), dict) and "cache_dir" in data["source"]:
            data["source"]["cache_dir"] = (current.get("source") or {}).get("cache_dir", data["source"]["cache_dir"])
        merged["data"] = data
        log.info("%s: evaluating on the checkpoint's data: %s (choose other data with data=...)", command,
                 describe_data(data))
    else:
        for key in ("sensor", "num_sweeps", "future_steps", "future_interval", "map_channels"):
            if key in stored_data:
                merged["data"][key] = stored_data[key]
        log.info("%s: evaluating on the data of the command line: %s (the checkpoint was trained on %s)", command,
                 describe_data(merged["data"]), describe_data(stored_data) if stored_data else "unrecorded data")
    return OmegaConf.create(merged)


def build_datamodule(cfg: DictConfig):
    from lfplatform.data.datamodule import LaserFlowDataModule

    return LaserFlowDataModule.from_config(_container(cfg.data))


def build_module(cfg: DictConfig, datamodule) -> "LaserFlowModule":
    """The module of the composed config for the data module's input layout (see
    :func:`lfplatform.training.restore.module_from_config`); the loader workers get ``trainer.runtime.loader_nice``."""
    from lfplatform.model.runtime import RuntimeConfig
    from lfplatform.training.restore import module_from_config

    config = OmegaConf.to_container(cfg, resolve=True)
    runtime = RuntimeConfig.from_config(config["trainer"].get("runtime"))  # speed only: format, threads
    datamodule.loader_worker_nice = runtime.loader_nice
    return module_from_config(config, datamodule)


def _hydra_runtime() -> Any:
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def with_sweep_job_identity(options: dict, hydra_cfg: Any) -> dict:
    """The WandbLogger ``options`` of a Hydra multirun (``-m``) job titled (when ``name`` is null) and tagged by
    its override string (``hydra.job.override_dirname``, e.g. ``fusion=early,seed=1``), so that the sweep's
    jobs are told apart on the dashboard; unchanged outside a multirun."""
    from hydra.types import RunMode

    if hydra_cfg is None or hydra_cfg.get("mode") != RunMode.MULTIRUN:
        return options
    overrides = hydra_cfg.job.get("override_dirname") or ""
    if not overrides:
        return options
    options = dict(options)
    if options.get("name") is None:
        options["name"] = overrides
    options["tags"] = [*(options.get("tags") or []), overrides]
    return options


def build_loggers(cfg: DictConfig, run_dir: Path, resume_step: int | None = None) -> list:
    """The CSV log every run writes (``<run_dir>/csv/metrics.csv``; a fit resumed from a checkpoint of global step
    ``resume_step`` keeps the file's rows of earlier steps) plus the ``logger`` config's, if any.

    ``cfg.logger`` is a ``_target_`` config (configs/logger/); its ``save_dir`` is ``run_dir``. For a
    WandbLogger, a multirun job is titled and tagged by its overrides (:func:`with_sweep_job_identity`),
    ``name: null`` is otherwise the run directory's name and ``mode: auto`` is ``$WANDB_MODE``, else online
    when a W&B account is configured and offline otherwise; ``mode: disabled`` adds no logger.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import get_class, instantiate
    from lightning.pytorch.loggers import WandbLogger

    from lfplatform.training.csv_log import ResumableCSVLogger

    loggers: list = [ResumableCSVLogger(save_dir=str(run_dir), name="csv", version="", resume_step=resume_step)]
    options = _container(cfg.get("logger")) or {}
    if not options:
        return loggers
    if not isinstance(options, dict) or "_target_" not in options:
        raise ConfigValueError("logger must be a _target_ config (configs/logger/); use logger=wandb, tensorboard or csv")
    try:
        target = get_class(options["_target_"])
    except Exception as err:
        raise ConfigValueError(f"logger._target_={options['_target_']}: {one_line_reason(err)}") from err
    options["save_dir"] = str(run_dir)
    if issubclass(target, WandbLogger):
        if importlib.util.find_spec("wandb") is None:
            log.info("logger=wandb: wandb is not installed (pip install 'lfplatform[wandb]'); logging to csv only "
                     "(logger=tensorboard for a dashboard without it)")
            return loggers
        options = with_sweep_job_identity(options, _hydra_runtime())
        if options.get("name") is None:
            options["name"] = run_dir.name
        if options.get("mode", "auto") == "auto":
            options["mode"] = os.environ.get("WANDB_MODE") or ("online" if _wandb_account_configured() else "offline")
        if options["mode"] == "disabled":
            return loggers
    try:
        logger = instantiate(options)
    except InstantiationException as err:
        raise ConfigValueError(f"logger ({options['_target_']}): {one_line_reason(err)}") from err
    if isinstance(logger, WandbLogger):
        # Lightning always passes wandb's removed `anonymous` setting (None), which wandb warns about at init
        logger._wandb_init.pop("anonymous", None)
    loggers.append(logger)
    return loggers


def build_callbacks(cfg: DictConfig, run_dir: Path) -> list:
    """The ``callbacks`` config's Lightning callbacks (configs/callbacks/), in config order; a ModelCheckpoint
    without ``dirpath`` writes to ``<run_dir>/checkpoints``."""
    from hydra.errors import InstantiationException
    from hydra.utils import get_class, instantiate
    from lightning.pytorch.callbacks import Callback, ModelCheckpoint

    configured = _container(cfg.get("callbacks")) or {}
    if not isinstance(configured, dict):
        raise ConfigValueError("callbacks must map names to _target_ configs (configs/callbacks/)")
    callbacks = []
    for name, options in configured.items():
        if options is None:
            continue
        if not isinstance(options, dict) or "_target_" not in options:
            raise ConfigValueError(f"callbacks.{name} needs a _target_ (a Lightning callback class), got {options!r}")
        try:
            target = get_class(options["_target_"])
            if issubclass(target, ModelCheckpoint) and options.get("dirpath") is None:
                options = {**options, "dirpath": str(run_dir / "checkpoints")}
            callback = instantiate(options)
        except (InstantiationException, ImportError, ValueError) as err:
            raise ConfigValueError(f"callbacks.{name} ({options['_target_']}): {one_line_reason(err)}") from err
        if not isinstance(callback, Callback):
            raise ConfigValueError(f"callbacks.{name}: {options['_target_']} is not a Lightning Callback")
        callbacks.append(callback)
    return callbacks


def _wandb_account_configured() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    return netrc.is_file() and "api.wandb.ai" in netrc.read_text(errors="ignore")


# Trainer options that are step or epoch counts (Lightning's own message for a string is a bare TypeError).
_TRAINER_COUNTS = {"max_steps", "min_steps", "max_epochs", "min_epochs", "log_every_n_steps", "accumulate_grad_batches",
                   "num_sanity_val_steps", "check_val_every_n_epoch", "num_nodes"}


def build_trainer(cfg: DictConfig, run_dir: Path, command: str, resume_step: int | None = None) -> L.Trainer:

    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from lfplatform.curriculum.callback import AlphaAnnealing
    from lfplatform.evaluation.dashboard_figures import DashboardFigures
    from lfplatform.evaluation.validation_dashboard import ValidationDashboard
    from lfplatform.training.checkpointing import LastCheckpoint, TrainingCounters
    from lfplatform.training.console import progress_callback

    # a terminal gets Rich's bar, other output (SLURM, nohup) a line every log_every_n_steps steps
    callbacks: list = [progress_callback(int(cfg.trainer.get("log_every_n_steps") or 50))]
    # range-image / BEV figures of the first evaluation.log_images batches, calibration curves after each epoch
    callbacks.append(DashboardFigures(int(cfg.evaluation.get("log_images", 0))))
    callbacks.append(ValidationDashboard())  # PR curves per class and hp_metric (the headline AP) per validation
    if command == "fit":
        every = cfg.get("checkpoint_every_n_steps")
        if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 0):
            raise ConfigValueError(f"checkpoint_every_n_steps must be an integer >= 0 or null, got {every!r}")
        callbacks += build_callbacks(cfg, run_dir)  # best-{step}.ckpt by the headline AP, lr monitor, summary
        callbacks += [
            # last.ckpt: the latest state, at every validation and every checkpoint_every_n_steps steps
            LastCheckpoint(run_dir / "checkpoints", every_n_steps=every),
            TrainingCounters(),  # the non-finite-loss counter goes on counting after a resume
            AlphaAnnealing(),
        ]
    if command == "test":
        from lfplatform.evaluation.nuscenes_results import nuscenes_callbacks

        callbacks += nuscenes_callbacks(cfg, run_dir)  # data=nuscenes: results_nusc.json + the devkit's metrics
    trainer_kwargs = dict(_container(cfg.trainer))
    trainer_kwargs.pop("runtime", None)  # not a Trainer argument: applied to the network by build_module
    for key in _TRAINER_COUNTS & set(trainer_kwargs):
        value = trainer_kwargs[key]
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigValueError(f"trainer.{key} must be an integer (or null), got {value!r}")
    try:
        return L.Trainer(
            default_root_dir=str(run_dir),
            logger=build_loggers(cfg, run_dir, resume_step),
            callbacks=callbacks,
            enable_model_summary=False,
            **trainer_kwargs,
        )
    except (TypeError, ValueError, MisconfigurationException) as err:
        raise ConfigValueError(f"invalid trainer config: {err}".replace("\n", " ")) from err


def report_results(cfg: DictConfig, trainer: L.Trainer, module, stage: str, run_dir: Path) -> None:
    """Save every metric (metrics_<stage>.json) and the calibration curves (calibration_<stage>.json), log the
    paper-style table to the dashboard, write it (results_<stage>.md / .json) and print it with the run directory."""
    from lfplatform.evaluation.calibration_file import write_calibration
    from lfplatform.evaluation.tables import log_results_table, results_markdown, write_results

    classes = module.classes[1:]
    times = tuple(float(t) for t in cfg.evaluation.forecast_times)
    iou = {name: float(cfg.evaluation.ap_iou.get(name, 0.5)) for name in classes}
    metrics = module.evaluation_results.metrics
    write_text_atomic(run_dir / f"metrics_{stage}.json", strict_json(metrics, indent=2, sort_keys=True))
    write_calibration(run_dir / f"calibration_{stage}.json", module.evaluation_results.calibration,
                      module.future_interval)
    log_results_table(trainer.loggers, stage, metrics, classes, times, step=trainer.global_step, iou_thresholds=iou)
    # Last: `lfplatform ablate` takes an existing results_<stage>.json as "this step finished".
    write_results(run_dir, stage, metrics, classes, times, iou_thresholds=iou)
    print(results_markdown(metrics, classes, times, stage=stage, iou_thresholds=iou), flush=True)
    print(f"run directory: {run_dir.resolve()}", flush=True)


@contextlib.contextmanager
def _checkpoint_fits(checkpoint: Path | None):
    """Turn torch's "Error(s) in loading state_dict" (weights of another architecture) into a one-line error."""
    try:
        yield
    except RuntimeError as exc:
        if checkpoint is None or "loading state_dict" not in str(exc):
            raise
        raise CheckpointError(
            f"ckpt_path={checkpoint}: its weights do not fit the model built from the checkpoint's config and the "
            f"overrides ({one_line_reason(exc)}); drop the overrides that change the network"
        ) from exc


# Sections whose added keys are checked elsewhere: Lightning validates the Trainer's keyword arguments, and
# hydra.utils.instantiate the arguments of the logger and of each callback (an added callback is a new key).
def _task_overrides() -> list[str]:
    """The command line's overrides of this Hydra job (empty outside a Hydra app)."""
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def run(command: str, cfg: DictConfig) -> None:
    from lfplatform.training.config_checks import check_added_keys
    from lfplatform.training.data_commands import export_data, generate_data

    if not command.startswith("data "):
        check_added_keys(_task_overrides())
    if command == "data generate":
        return generate_data(cfg)
    if command == "data export":
        return export_data(cfg)
    log.info("network: %s", " ".join(f"{group}={cfg[group].name}" for group in NETWORK_GROUPS))
    from lfplatform.decode.zero_motion import FORECASTS
    from lfplatform.training.checkpointing import save_last_checkpoint

    forecast = cfg.evaluation.get("forecast", "model")
    if forecast not in FORECASTS:
        raise ConfigValueError(f"evaluation.forecast={forecast} is not a forecast; use one of {', '.join(FORECASTS)}")
    from lfplatform.training.config_checks import check_run_config, check_seed

    run_dir = run_directory()
    L.seed_everything(check_seed(cfg.seed), workers=True)
    checkpoint = resolve_checkpoint(cfg)
    # Read (weights_only) and checked before anything else runs; Lightning reads it again with weights_only too.
    loaded = load_checkpoint(checkpoint) if checkpoint is not None else None
    if command == "fit" and loaded is not None and "loops" not in loaded:
        raise CheckpointError(
            f"ckpt_path={checkpoint} holds weights but no training state to resume; resume from a last.ckpt or "
            "best-*.ckpt that `lfplatform fit` wrote"
        )
    cfg = model_config_for(cfg, loaded, command, _task_overrides())
    check_run_config(OmegaConf.to_container(cfg, resolve=True))  # values read only at the first step / validation
    datamodule = build_datamodule(cfg)
    module = build_module(cfg, datamodule)
    resume_step = int(loaded.get("global_step", 0)) if command == "fit" and loaded is not None else None
    trainer = build_trainer(cfg, run_dir, command, resume_step)

    if command == "fit":
        if checkpoint is not None:
            log.info("resuming from %s", checkpoint)
        with _checkpoint_fits(checkpoint):
            trainer.fit(module, datamodule=datamodule, ckpt_path=str(checkpoint) if checkpoint else None,
                        weights_only=True)
        results = module.evaluation_results
        if results is None or results.step != trainer.global_step:  # no validation ran at the final step
            trainer.validate(module, datamodule=datamodule, verbose=False)
        # last.ckpt is written at validations (and every N steps); make it the final state whatever the interval.
        save_last_checkpoint(trainer, run_dir / "checkpoints")
        print(f"rank {trainer.global_rank}: training finished at global step {trainer.global_step}", flush=True)
        stage = "val"
    elif command in ("validate", "test"):
        if checkpoint is None:
            raise ConfigValueError(f"{command} needs a checkpoint: ckpt_path=PATH or ckpt_path=last")
        run = trainer.validate if command == "validate" else trainer.test
        with _checkpoint_fits(checkpoint):
            run(module, datamodule=datamodule, ckpt_path=str(checkpoint), verbose=False, weights_only=True)
        stage = "val" if command == "validate" else "test"
    elif command == "predict":
        from lfplatform.training.predict_command import predict

        return predict(cfg, trainer, module, datamodule, loaded, run_dir)
    else:
        raise ConfigValueError(f"unknown command '{command}'")
    if trainer.is_global_zero:
        report_results(cfg, trainer, module, stage, run_dir)
