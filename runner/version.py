"""The ``--version`` line of ``nhstab`` and ``nhstab-run``: what a run id hashes (version and
source hash), the Python and Hydra it runs on, and where nhstab was imported from.
"""

from __future__ import annotations

import argparse
import platform
import sys
from importlib.metadata import version as dist_version
from pathlib import Path

__all__ = ["version_text", "VersionAction"]


def version_text(prog: str) -> str:
    """``PROG VERSION (source HASH; Python X.Y.Z; Hydra X.Y.Z) from DIR``."""
    import nhstab

    where = Path(nhstab.__file__).resolve().parent
    return (f"{prog} {nhstab.__version__} (source {nhstab.source_hash()}; "
            f"Python {platform.python_version()}; Hydra {dist_version('hydra-core')}) from {where}")


class VersionAction(argparse.Action):
    """``--version``: print :func:`version_text` and exit 0 (computed only when asked, so that
    building the parser does not import the numerics)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the version, source hash and installation, and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        sys.stdout.write(version_text(parser.prog) + "\n")  # stdout, as argparse's own
        parser.exit()
