"""The ``lfplatform`` command: ``fit | validate | test | predict`` and ``data generate`` (Hydra apps),
``plugins list``, ``bench`` and ``ablate``.

The subcommand is kept in the environment variable ``LFPLATFORM_COMMAND`` and removed from ``sys.argv``
before Hydra parses it: Lightning's DDP launcher re-executes ``sys.argv`` for ranks > 0, and those
processes read the subcommand back from the (inherited) environment.
"""

from __future__ import annotations

import logging
import os
import re
import sys
from pathlib import Path

COMMAND_ENV = "LFPLATFORM_COMMAND"
HYDRA_COMMANDS = ("fit", "validate", "test", "predict", "data")
COMMANDS = HYDRA_COMMANDS + ("plugins", "bench", "ablate")
# Config groups that are not in the primary defaults list (so that ``+fusion=...`` works as typed) and the
# choice filled in when the user gives none.
APPENDED_GROUPS = {"fusion": "proposed", "curriculum": "uncertainty", "head": "vehicle"}

USAGE = """\
usage: lfplatform COMMAND [hydra overrides ...] [--verbose]

commands:
  fit            train (default: +fusion=proposed +curriculum=uncertainty +head=vehicle on simulated data)
  validate       evaluate a checkpoint on the validation split (ckpt_path=...)
  test           evaluate a checkpoint on the test split (ckpt_path=...)
  predict        run a checkpoint over a split and write its detections and forecasts
  data generate  write a dataset: lfplatform data generate data=<preset> out=DIR
  plugins list   list the registered fusion, curriculum, head and source parts and where they come from
  ablate         the reproduction study: train and test the paper's ablation rows on data=simbench over
                 seeds (resumable, --background) and write the tables (`lfplatform ablate --help`)
  bench          measure latency per stage, streaming vs full, throughput, FLOP/s, RV vs BEV range scaling
                 (`lfplatform bench --help` for its options)

Overrides use Hydra syntax, e.g. `lfplatform fit +fusion=early trainer.max_steps=100`; `-m` runs sweeps.
`lfplatform fit --help` shows the config groups; `--cfg job` prints the composed config.
"""

log = logging.getLogger("lfplatform")


class UserError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


def _config_dir() -> str:
    import lfplatform.configs

    return str(Path(lfplatform.configs.__file__).resolve().parent)


def _group_options(group: str) -> list[str]:
    """Config names available in a group, from lfplatform's configs and installed plugins."""
    from hydra_plugins.lfplatform_searchpath.lfplatform_searchpath import plugin_config_folders

    folders = [Path(_config_dir())] + [folder for _, folder in plugin_config_folders()]
    names = {p.stem for folder in folders for p in (folder / group).glob("*.yaml")}
    return sorted(names)


_GROUP_OVERRIDE = re.compile(r"^(?P<prefix>[+~]*)(?P<group>[A-Za-z_]+)=(?P<value>.*)$")


def normalise_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """Spell appended groups with ``+`` (``fusion=early`` means ``+fusion=early``), check their values
    against the available configs, and fill in the groups the user left out.

    Returns the new override list and the overrides that were filled in.
    """
    groups = {p.name for p in Path(_config_dir()).iterdir() if p.is_dir() and p.name != "hydra"} | set(APPENDED_GROUPS)
    result, seen = [], set()
    for item in overrides:
        match = _GROUP_OVERRIDE.match(item)
        if not match or match["group"] not in groups or "~" in match["prefix"]:
            result.append(item)
            continue
        group, value = match["group"], match["value"]
        available = _group_options(group)
        spelling = f"+{group}=NAME" if group in APPENDED_GROUPS else f"{group}=NAME"
        for choice in filter(None, value.split(",")):
            if choice not in available:
                raise UserError(f"unknown {group} '{choice}'; available: {', '.join(available)} (use {spelling})")
        if group in APPENDED_GROUPS:
            seen.add(group)
            result.append(f"+{group}={value}")
        else:
            result.append(item)
    filled = [f"+{group}={default}" for group, default in APPENDED_GROUPS.items() if group not in seen]
    # Hydra's argparse takes the overrides as one positional run: put the filled ones next to the user's.
    positions = [i for i, item in enumerate(result) if "=" in item and not item.startswith("-")]
    at = positions[-1] + 1 if positions else 0
    return result[:at] + filled + result[at:], filled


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

    from lfplatform.registry import RegistryError

    @hydra.main(config_path=_config_dir(), config_name="lfplatform", version_base="1.3")
    def app(cfg: DictConfig) -> None:
        from lfplatform.training import commands

        try:
            commands.run(command, cfg)
        except (UserError, RegistryError, commands.ConfigValueError) as err:
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            print(f"lfplatform {command}: error: {err}", file=sys.stderr)
            sys.exit(2)

    app()


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if "--verbose" in args:
        args.remove("--verbose")
        os.environ["HYDRA_FULL_ERROR"] = "1"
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
    if command == "bench":
        from lfplatform.bench.run import main as bench_main

        sys.exit(bench_main(args))
    if command == "data":
        if args[:1] != ["generate"]:
            print("lfplatform data: error: use `lfplatform data generate data=<preset> out=DIR`", file=sys.stderr)
            sys.exit(2)
        args.pop(0)
        command = "data generate"

    try:
        overrides, filled = normalise_overrides(args) if command in ("fit", "validate", "test", "predict") else (args, [])
    except UserError as err:
        print(f"lfplatform {command}: error: {err}", file=sys.stderr)
        sys.exit(2)
    if filled and "--help" not in overrides and "--cfg" not in " ".join(overrides):
        os.environ["LFPLATFORM_FILLED_DEFAULTS"] = " ".join(filled)
    sys.argv = [sys.argv[0]] + overrides
    _run_hydra(command)


if __name__ == "__main__":
    main()
