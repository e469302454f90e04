"""An installed nhstab plug-in's config groups on Hydra's search path (docs/plugins.md).

A plug-in package names the package holding its config groups under the entry-point group
``nhstab.configs`` (:data:`runner.compose.PLUGIN_CONFIGS`)::

    [project.entry-points."nhstab.configs"]
    nhstab_supertwisting = "nhstab_supertwisting.conf"

and Hydra then finds ``controller=super_twisting`` after ``pip install``, with no
``--config-dir`` (Hydra's ``SearchPathPlugin`` convention); nhstab's own configs come first,
so a plug-in cannot shadow them. Hydra runs this for every app in the environment: where the
``runner`` first on the path has no plug-in configs to give, it adds nothing.
"""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class NhstabPluginConfigs(SearchPathPlugin):
    """Append ``pkg://<package>`` of every ``nhstab.configs`` entry point."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        try:
            from runner.compose import plugin_config_packages
        except ImportError:  # another runner first on the path (or none): nothing to add
            return

        for name, package in plugin_config_packages().items():
            search_path.append(provider=f"nhstab-plugin:{name}", path=f"pkg://{package}")
