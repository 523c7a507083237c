"""Test set-up shared by every test file, and the skip policy of the suite.

A test may skip for one reason only: material in ``../shared`` (the real data sets, the ROS 2 tools)
is absent on this machine; it says so through :func:`require_shared` (or the fixtures below). Under
``CI=true`` any other skip (a missing ROS package, an executable not built, an import error) turns
the run into a failure, listed at the end: a broken build must never pass as a skipped test.
"""

import os
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"
SHARED_DATA = SHARED / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes_redkitchen_seq01"
RIO10_META = SHARED_DATA / "rio10"

#: the start of the reason of every allowed skip; the path after it must really be absent
SHARED_SKIP_PREFIX = "absent from ../shared:"
_SHARED_SKIP = re.compile(re.escape(SHARED_SKIP_PREFIX) + r" (\S+)")

os.environ.setdefault("MPLBACKEND", "Agg")


def require_shared(rel: str) -> Path:
    """``../shared/<rel>`` (a file or directory), or skip the test because it is absent."""
    path = SHARED / rel
    if not path.exists():
        pytest.skip(f"{SHARED_SKIP_PREFIX} {rel} (real data or tools kept beside the project)")
    return path


@pytest.fixture
def seven_scenes_dir() -> Path:
    require_shared("data/7scenes_redkitchen_seq01/camera-intrinsics.txt")
    return SEVEN_SCENES


@pytest.fixture
def rio10_meta_dir() -> Path:
    require_shared("data/rio10/metadata.json")
    return RIO10_META


# ---------------------------------------------------------------------------------- skip policy


def ci_enabled() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def _skip_reason(report) -> str:
    lr = report.longrepr
    if isinstance(lr, tuple) and len(lr) == 3:
        return str(lr[2]).removeprefix("Skipped: ")
    return str(lr)


def skip_is_allowed(reason: str) -> bool:
    """True for a skip of :func:`require_shared` whose ``../shared`` path is indeed absent."""
    m = _SHARED_SKIP.match(reason)
    return bool(m) and not (SHARED / m.group(1)).exists()


def _record(config, report) -> None:
    if not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = _skip_reason(report)
    if not skip_is_allowed(reason):
        config.stash.setdefault(_DISALLOWED, []).append(f"{report.nodeid or '<collection>'}: {reason}")


_DISALLOWED = pytest.StashKey[list]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _record(item.config, outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _record(collector.config, outcome.get_result())


def pytest_sessionfinish(session, exitstatus):
    if ci_enabled() and session.config.stash.get(_DISALLOWED, []) and exitstatus in (0, 5):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    disallowed = config.stash.get(_DISALLOWED, [])
    if not disallowed:
        return
    if ci_enabled():
        terminalreporter.section(f"{len(disallowed)} disallowed skip(s) under CI=true: the run fails", sep="=", red=True)
    else:
        terminalreporter.section(f"{len(disallowed)} skip(s) that would fail the run under CI=true", sep="=", yellow=True)
    for line in disallowed:
        terminalreporter.line(line)
