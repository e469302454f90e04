"""Check that nhstab runs from an installed wheel, not from a source checkout (.ci/wheel-check).

    python .ci/check_installed.py SOURCE_DIR EXPECTED_SOURCE_HASH

Run with the wheel environment's Python from a directory outside SOURCE_DIR. Fails (exit 1,
one line per problem) unless every package, config, template and the Hydra sweeper plugin is
imported from that environment's site-packages, the configs and templates are the source
tree's complete set, the license ships in the distribution's metadata, and ``nhstab``'s source
hash (part of every run id) equals the source tree's.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import sys
import sysconfig
from pathlib import Path


def _under(path: Path, root: Path) -> bool:
    return path.resolve().is_relative_to(root.resolve())


def problems(src: Path, expected_hash: str) -> list[str]:
    site = Path(sysconfig.get_paths()["purelib"])
    out = []
    for name in ("nhstab", "runner", "reports", "runner.conf",
                 "hydra_plugins.nhstab_batched_sweeper"):
        mod = importlib.import_module(name)
        where = Path(mod.__file__)
        if not _under(where, site) or _under(where, src):
            out.append(f"{name} imported from {where}, not from {site}")
    for pkg, pattern in (("runner/conf", "**/*.yaml"), ("reports/templates", "*.j2")):
        want = {p.relative_to(src / pkg).as_posix() for p in (src / pkg).glob(pattern)}
        have = {p.relative_to(site / pkg).as_posix() for p in (site / pkg).glob(pattern)}
        if not want or want - have:
            out.append(f"{pkg}: missing from the wheel: {sorted(want - have) or 'everything'}")

    from hydra.core.plugins import Plugins
    from hydra.plugins.sweeper import Sweeper

    sweepers = {f"{c.__module__}.{c.__name__}": Path(sys.modules[c.__module__].__file__)
                for c in Plugins.instance().discover(Sweeper)}
    ours = {k: v for k, v in sweepers.items() if "nhstab_batched_sweeper" in k}
    if not ours or not all(_under(v, site) for v in ours.values()):
        out.append(f"Hydra did not find the batched sweeper in {site}: {sweepers}")

    dist = md.distribution("nhstab")
    licenses = [f for f in dist.files or () if f.name == "LICENSE"]
    if not licenses or licenses[0].read_text() != (src / "LICENSE").read_text():
        out.append(f"LICENSE is not in the distribution's metadata: {licenses}")

    import nhstab

    if nhstab.source_hash() != expected_hash:
        out.append(f"nhstab.source_hash() is {nhstab.source_hash()} from the wheel, "
                   f"{expected_hash} from the source tree (a module is missing or differs)")
    return out


def main(argv: list[str]) -> int:
    src, expected = Path(argv[0]), argv[1]
    found = problems(src, expected)
    for line in found:
        print(f"check_installed: {line}", file=sys.stderr)
    if not found:
        print(f"check_installed: nhstab, its configs, templates, license and Hydra plugin come "
              f"from {sysconfig.get_paths()['purelib']}")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
