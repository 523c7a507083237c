"""The suite's skip policy (test/conftest.py): under CI=true only skips for absent ../shared material
pass; any other skip fails the run and is listed. Checked on a throw-away project laid out like this
one (project/test/conftest.py = our conftest, ../shared beside it), run by pytest in a subprocess."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

ALLOWED = '''
from conftest import require_shared

def test_data_present():
    assert require_shared("data/present.txt").read_text() == "x"

def test_data_absent():
    require_shared("data/absent")
'''

DISALLOWED = {
    "plain": 'import pytest\n\ndef test_a():\n    pytest.skip("rclpy is not importable")\n',
    "module": 'import pytest\npytest.importorskip("no_such_module_nr_reloc_test")\n\ndef test_a():\n    pass\n',
    "fixture": ('import pytest\n\n@pytest.fixture\ndef exe():\n    pytest.skip("installed executable missing")\n\n'
                'def test_a(exe):\n    pass\n'),
    # The allowed prefix, but the path is there: a skip of something else dressed as absent data.
    "present": ('import pytest\nfrom conftest import SHARED_SKIP_PREFIX\n\n'
                'def test_a():\n    pytest.skip(f"{SHARED_SKIP_PREFIX} data/present.txt")\n'),
}


def run_project(tmp_path: Path, files: dict[str, str], ci: str | None) -> subprocess.CompletedProcess:
    proj = tmp_path / "project"
    (proj / "test").mkdir(parents=True)
    shutil.copy(HERE / "conftest.py", proj / "test" / "conftest.py")
    (tmp_path / "shared" / "data").mkdir(parents=True)
    (tmp_path / "shared" / "data" / "present.txt").write_text("x")
    for name, text in files.items():
        (proj / "test" / f"test_{name}.py").write_text(text)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", "test"],
                          cwd=proj, env=env, capture_output=True, text=True, timeout=120)


def test_absent_shared_data_is_the_one_allowed_skip_under_ci(tmp_path):
    r = run_project(tmp_path, {"allowed": ALLOWED}, ci="true")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 passed, 1 skipped" in r.stdout
    assert "disallowed" not in r.stdout


@pytest.mark.parametrize("kind", sorted(DISALLOWED))
def test_any_other_skip_fails_the_run_under_ci_and_is_listed(tmp_path, kind):
    r = run_project(tmp_path, {"allowed": ALLOWED, kind: DISALLOWED[kind]}, ci="true")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "1 disallowed skip(s) under CI=true: the run fails" in r.stdout, r.stdout
    listed = r.stdout.split("disallowed skip(s) under CI=true")[1]
    assert f"test_{kind}.py" in listed and "test_allowed.py" not in listed


def test_outside_ci_other_skips_pass_but_are_named(tmp_path):
    r = run_project(tmp_path, {"allowed": ALLOWED, **DISALLOWED}, ci=None)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{len(DISALLOWED)} skip(s) that would fail the run under CI=true" in r.stdout, r.stdout


def test_no_test_skips_on_an_import_error_of_our_own_packages():
    """importorskip of nr_reloc / nr_reloc_msgs would turn a broken build into a skip."""
    offenders = [f"{p.name}:{i}" for p in sorted(HERE.rglob("*.py")) if p != Path(__file__).resolve()
                 for i, line in enumerate(p.read_text().splitlines(), 1)
                 if "importorskip(" in line and ('"nr_reloc' in line or "'nr_reloc" in line)]
    assert not offenders, offenders
