"""What the suite needs beyond the README's install, and CI's refusal of skips.

The README's install (``pip install -e '.[test]'``) runs every test but those that need an
extra, the example plug-in, Debian's chromium or a SLURM cluster; those skip, each naming what
to install (``pytest.importorskip(..., reason=...)`` or a ``skipif``, in the test file). CI
installs all of them and sets ``NHSTAB_REQUIRE_ALL=1``: then a skip, of a test or of a whole
file, is reported as a failure, so nothing silently stops being tested there.
"""

from __future__ import annotations

import os

import pytest

#: set by .ci/run: every skip fails
REQUIRE_ALL = "NHSTAB_REQUIRE_ALL"


def _refused(reason: str) -> str:
    return (f"{REQUIRE_ALL}=1 refuses skips (CI installs every extra, the example plug-in, "
            f"chromium and SLURM): {reason}")


def _skip_reason(longrepr) -> str:
    # a skip's longrepr is (path, line, "Skipped: reason")
    return longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if os.environ.get(REQUIRE_ALL) == "1" and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = _refused(_skip_reason(report.longrepr))


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if os.environ.get(REQUIRE_ALL) == "1" and report.skipped:
        report.outcome = "failed"
        report.longrepr = _refused(_skip_reason(report.longrepr))
