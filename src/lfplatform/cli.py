"""The ``lfplatform`` command: ``fit | validate | test | predict``, ``data generate`` and ``data export`` (Hydra apps),
``plugins list``, ``bench``, ``ablate`` and ``export``.

The subcommand is kept in the environment variable ``LFPLATFORM_COMMAND`` and removed from ``sys.argv``
before Hydra parses it: Lightning's DDP launcher re-executes ``sys.argv`` for ranks > 0, and those
processes read the subcommand back from the (inherited) environment.

Errors in what the user typed or handed in are caught once, in :func:`main`: a
:class:`~lfplatform.errors.UserError` (every module's config, data and checkpoint errors derive from it), Hydra's
own composition and override errors, and omegaconf's missing-value and interpolation errors print one line,
``lfplatform <command>: error: <message>``, and exit with code 2; ``--verbose`` (or ``LFPLATFORM_VERBOSE=1``)
prints the traceback before that line. Anything else is a bug: a traceback and exit code 1.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import sys
from pathlib import Path

from lfplatform import configs_dir
from lfplatform.errors import USER_ERROR_EXIT_CODE, VERBOSE_ENV, UserError, one_line, print_traceback_if_verbose

COMMAND_ENV = "LFPLATFORM_COMMAND"
HYDRA_COMMANDS = ("fit", "validate", "test", "predict", "data")
COMMANDS = HYDRA_COMMANDS + ("plugins", "bench", "ablate", "export")
USAGE = """\
usage: lfplatform COMMAND [hydra overrides ...] [--verbose]

commands:
  fit            train (default: fusion=proposed curriculum=uncertainty head=vehicle on simulated data)
  validate       evaluate a checkpoint on the validation split (ckpt_path=...)
  test           evaluate a checkpoint on the test split (ckpt_path=...)
  predict        run a checkpoint over a split and write its detections and forecasts
  data generate  write a dataset: lfplatform data generate data=<preset> out=DIR
  data export    write a split of any source (nuScenes included) as MCAP logs, one per scene, to open in
                 Foxglove next to the predictions: lfplatform data export data=<preset> input=val out=DIR
  plugins list   list the registered fusion, curriculum, head and source parts and where they come from
  ablate         the reproduction study: train and test the paper's ablation rows on data=simbench over
                 seeds (resumable, --background) and write the tables (`lfplatform ablate --help`)
  export         write a checkpoint's network as ONNX or a torch.export program, checked against eager
                 (`lfplatform export --help`)
  bench          measure latency per stage, streaming vs full, throughput, FLOP/s, RV vs BEV range scaling
                 (`lfplatform bench --help` for its options)

Overrides use Hydra syntax, e.g. `lfplatform fit fusion=early trainer.max_steps=100` (`+fusion=early` works too);
`-m` runs sweeps (`lfplatform fit -m 'fusion=choice(early,late)'`); `trainer.ARG=VALUE` sets any Lightning
Trainer argument; `debug=fdr` is a fast_dev_run on a tiny dataset.
`lfplatform fit --help` shows the config groups; `--cfg job` prints the composed config.
A mistake in what you typed or gave prints one line and exits with code 2; `--verbose` adds the traceback.
"""

log = logging.getLogger("lfplatform")


def _defaults_list_groups() -> set[str]:
    """The config groups chosen in the defaults list of configs/lfplatform.yaml (data, model, fusion, ...)."""
    from omegaconf import OmegaConf

    defaults = OmegaConf.load(Path(configs_dir()) / "lfplatform.yaml").get("defaults", [])
    return {key for entry in defaults if not isinstance(entry, str) for key in entry}


_ADDED_GROUP = re.compile(r"^\+(?P<group>[A-Za-z_]+)=")
_TRAINER_ARGUMENT = re.compile(r"^trainer\.(?P<argument>[A-Za-z_]+)=")


def _trainer_arguments() -> set[str]:
    import inspect

    import lightning

    return set(inspect.signature(lightning.Trainer.__init__).parameters) - {"self"}


def hydra_overrides(args: list[str]) -> list[str]:
    """The command line as Hydra takes it.

    - ``+group=NAME`` for a group in the defaults list becomes ``group=NAME`` (Hydra refuses to append a group
      that is already chosen), so ``+fusion=early`` works as typed, sweeps (``+fusion=choice(early,late)``)
      included;
    - ``trainer.ARG=VALUE`` for a Lightning Trainer argument becomes ``++trainer.ARG=VALUE`` (set or add), so
      that any Trainer argument can be set without knowing whether the trainer config lists it.

    Anything else is passed on unchanged; Hydra checks the choices and keys.
    """
    groups = _defaults_list_groups()
    trainer_arguments: set[str] | None = None
    result = []
    for item in args:
        added = _ADDED_GROUP.match(item)
        trainer = _TRAINER_ARGUMENT.match(item)
        if added and added["group"] in groups:
            item = item[1:]
        elif trainer:
            trainer_arguments = _trainer_arguments() if trainer_arguments is None else trainer_arguments
            if trainer["argument"] in trainer_arguments:
                item = f"++{item}"
        result.append(item)
    return result


_RUN_NAME = re.compile(r"^\+*run_name=(?P<value>.*)$")


def check_run_name(overrides: list[str]) -> None:
    """A run directory is ``output_root/run_name``: run_name must be one folder name, so that a run never
    writes outside output_root (``run_name=../..`` would put its checkpoints two levels above it)."""
    for item in overrides:
        match = _RUN_NAME.match(item)
        if not match:
            continue
        for name in match["value"].split(","):
            name = name.strip().strip("'\"")
            if name in ("", ".", "..") or "/" in name or "\\" in name:
                raise UserError(
                    f"run_name={match['value']}: a run name is one folder name under output_root (no '/', '..' or "
                    "empty name); use output_root=DIR to put runs elsewhere"
                )


def _plugins_list() -> None:
    from rich.console import Console
    from rich.table import Table

    from lfplatform.registry import REGISTRIES

    table = Table(title="lfplatform plugins")
    table.add_column("kind")
    table.add_column("name")
    table.add_column("from")
    for kind, registry in REGISTRIES.items():
        for name in registry.names():
            table.add_row(kind, name, registry.origin(name))
    Console().print(table)


def _run_hydra(command: str) -> None:
    import hydra
    from omegaconf import DictConfig

    failed: list[BaseException] = []

    @hydra.main(config_path=configs_dir(), config_name="lfplatform", version_base="1.3")
    def app(cfg: DictConfig) -> None:
        from lfplatform.training import commands
        from lfplatform.training.console import configure_console_logging

        configure_console_logging()  # each log line once (Hydra's handler), no tips

        try:
            commands.run(command, cfg)
        except Exception as error:
            if user_error_message(error) is None:
                raise
            # Kept from Hydra (which would print "Error executing job with overrides: ..." before it) and raised
            # below, once Hydra has finished; in a multirun the other jobs still run, as Hydra does on failure.
            failed.append(error)

    # Hydra re-raises instead of printing a shortened traceback itself: main() reports what it raised.
    os.environ["HYDRA_FULL_ERROR"] = "1"
    app()
    if failed:
        raise failed[0]


# What the machine, not the code, got wrong: a full disk or quota, a read-only or forbidden folder.
_ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}


def user_error_message(error: BaseException) -> str | None:
    """The one-line message of a user-facing error, or None for anything else (a bug)."""
    if isinstance(error, UserError):
        return one_line(str(error))
    if isinstance(error, OSError) and error.errno in _ENVIRONMENT_ERRNOS:
        where = f" ({error.filename})" if error.filename else ""
        return (f"{error.strerror or error}{where}; free space, fix the permissions, or point output_root / "
                "LFPLATFORM_CACHE / out= elsewhere")
    if "hydra" in sys.modules:
        from hydra.errors import CompactHydraException, MissingConfigException

        missing = getattr(error, "missing_cfg_file", None) or ""
        if isinstance(error, MissingConfigException) and error.options and "/" in missing:
            group, name = missing.rsplit("/", 1)
            return f"unknown {group} '{name}'; available: {', '.join(error.options)} (use {group}=NAME)"
        if isinstance(error, CompactHydraException):
            unknown = re.match(r"Could not override '([^']+)'", str(error))
            hint = _unknown_key_hint(unknown[1]) if unknown else ""
            if hint:
                return f"Could not override '{unknown[1]}': {hint}"
            # "Could not override 'x.y'. To append to your config use +x.y=1" + omegaconf's "Key 'y' is not in struct"
            parts = [str(error)]
            cause = error.__cause__
            if cause is not None and str(cause).strip() and str(cause).splitlines()[0] not in parts[0]:
                parts.append(str(cause).splitlines()[0])
            return one_line("\n".join(parts))
    if "omegaconf" in sys.modules:
        from omegaconf.errors import InterpolationResolutionError, MissingMandatoryValue

        if isinstance(error, MissingMandatoryValue):
            key = getattr(error, "full_key", "") or ""
            hint = f"; set it on the command line ({key}=...)" if key else ""
            return one_line(str(error)) + hint
        if isinstance(error, InterpolationResolutionError):
            return one_line(str(error))
    return None


def _unknown_key_hint(key: str) -> str:
    """``fusion has no 'chanels' (did you mean fusion.channels?)`` for an override of a key the config lacks,
    from the config composed with the command line's other overrides; "" when that cannot be told."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from lfplatform.errors import near_keys

    others = [item for item in sys.argv[1:] if "=" in item and not item.startswith("-")
              and item.lstrip("+~").split("=", 1)[0] != key]
    try:
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
            config = compose(config_name="lfplatform", overrides=others)
        where, missing, hint = near_keys(config, key)
    except Exception:  # a sweep, or another error in the overrides: keep Hydra's message
        return ""
    finally:
        GlobalHydra.instance().clear()
    return f"{where} has no '{missing}' ({hint})" if where else ""


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if "--verbose" in args:
        args.remove("--verbose")
        os.environ[VERBOSE_ENV] = "1"  # inherited by DDP ranks and the study's runs
    try:
        _main(args)
    except BrokenPipeError:
        # The reader of the output went away (`lfplatform ablate --status | head`): stop quietly, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at interpreter exit
        sys.exit(1)
    except Exception as error:
        message = user_error_message(error)
        if message is None:
            raise
        print_traceback_if_verbose()
        command = os.environ.get(COMMAND_ENV, "")
        prefix = f"lfplatform {command}" if command else "lfplatform"
        print(f"{prefix}: error: {message}", file=sys.stderr, flush=True)
        sys.exit(USER_ERROR_EXIT_CODE)


def _main(args: list[str]) -> None:
    if not args and COMMAND_ENV not in os.environ or args[:1] in (["-h"], ["--help"]):
        print(USAGE, end="")
        sys.exit(0 if args else 2)
    if args and args[0] in COMMANDS:
        command = args.pop(0)
        os.environ[COMMAND_ENV] = command
    elif COMMAND_ENV in os.environ:
        command = os.environ[COMMAND_ENV]  # a DDP rank re-executed by Lightning
    else:
        print(f"lfplatform: error: unknown command '{args[0]}'; choose one of {', '.join(COMMANDS)}", file=sys.stderr)
        sys.exit(2)

    if command == "plugins":
        if args not in ([], ["list"]):
            print("lfplatform plugins: error: the only subcommand is `lfplatform plugins list`", file=sys.stderr)
            sys.exit(2)
        _plugins_list()
        return
    if command == "ablate":
        from lfplatform.study.command import main as ablate_main

        sys.exit(ablate_main(args))
    if command == "export":
        from lfplatform.export.command import main as export_main

        sys.exit(export_main(args))
    if command == "bench":
        from lfplatform.bench.run import main as bench_main

        sys.exit(bench_main(args))
    if command == "data":
        if args[:1] not in (["generate"], ["export"]):
            print("lfplatform data: error: use `lfplatform data generate data=<preset> out=DIR` or "
                  "`lfplatform data export data=<preset> input=SPLIT out=DIR`", file=sys.stderr)
            sys.exit(2)
        command = f"data {args.pop(0)}"
        os.environ[COMMAND_ENV] = command  # the error prefix names the subcommand

    overrides = hydra_overrides(args)
    check_run_name(overrides)
    sys.argv = [sys.argv[0]] + overrides
    _run_hydra(command)


if __name__ == "__main__":
    main()
