"""An installed nhstab plug-in's config groups on Hydra's search path (docs/plugins.md).

A plug-in package names the package holding its config groups under the entry-point group
``nhstab.configs`` (:data:`runner.compose.PLUGIN_CONFIGS`)::

    [project.entry-points."nhstab.configs"]
    nhstab_supertwisting = "nhstab_supertwisting.conf"

and Hydra (every ``nhstab-run``, the compose API, the sweepers) then finds
``controller=super_twisting`` in it after ``pip install``, with no ``--config-dir``: this is
Hydra's ``SearchPathPlugin`` convention. nhstab's own configs come first, so a plug-in cannot
shadow them.
"""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class NhstabPluginConfigs(SearchPathPlugin):
    """Append ``pkg://<package>`` of every ``nhstab.configs`` entry point."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        from runner.compose import plugin_config_packages

        for name, package in plugin_config_packages().items():
            search_path.append(provider=f"nhstab-plugin:{name}", path=f"pkg://{package}")
