"""Hydra SearchPathPlugin: adds the config folders of installed lfplatform plugins.

A plugin distribution declares an entry point in group ``lfplatform.configs`` whose value is an importable
package holding Hydra config groups (for example ``fusion/myfusion.yaml``). The plugin acts only for
lfplatform's own app, so other Hydra apps in the same environment are untouched.
"""

from __future__ import annotations

import warnings
from importlib.metadata import entry_points
from pathlib import Path

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


def _is_lfplatform_app(search_path: ConfigSearchPath) -> bool:
    from lfplatform import configs_dir

    ours = configs_dir()
    return any(
        element.provider == "main" and element.path.replace("file://", "").rstrip("/") == ours
        for element in search_path.get_path()
    )


class LfplatformSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if not _is_lfplatform_app(search_path):
            return
        for name, folder in plugin_config_folders():
            search_path.append(provider=f"lfplatform-plugin:{name}", path=f"file://{folder}")


def plugin_config_folders() -> list[tuple[str, Path]]:
    """(entry-point name, config folder) of every installed plugin that ships Hydra configs."""
    folders = []
    for ep in entry_points(group="lfplatform.configs"):
        try:
            module = ep.load()
        except Exception as err:  # a broken plugin is reported, not fatal
            warnings.warn(f"lfplatform: skipping the configs of plugin '{ep.name}': {err}")
            continue
        folders.append((ep.name, Path(module.__file__).resolve().parent))
    return folders
