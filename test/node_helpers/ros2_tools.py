"""The real ROS 2 Jazzy command line (``ros2 launch / lifecycle / param / service / topic``) for
tests, installed from ``../shared/ros2-tools`` (wheels + composition_interfaces) into the build
tree, never into the project's virtual environment.

``build/ros2-tools/venv`` is a virtual environment of its own that sees the project's packages
(a ``.pth`` adds the project venv's site-packages) and holds only the CLI wheels;
``build/ros2-tools/ws`` is the colcon install space of composition_interfaces. The same steps as
the shared folder's install.sh, with the project venv on AMENT_PREFIX_PATH while building.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

from node_helpers.ros_procs import ROOT

SHARED_TOOLS = ROOT.parent / "shared" / "ros2-tools"
BASE = ROOT / "build" / "ros2-tools"
VENV = BASE / "venv"
WS = BASE / "ws"
ROS2 = VENV / "bin" / "ros2"
_READY = BASE / ".ready"


def _stamp() -> str:
    return "\n".join(sorted(p.name for p in (SHARED_TOOLS / "wheels").glob("*.whl")))


def ensure_installed() -> str | None:
    """Install the CLI once (about a minute); None when ready, else why it is not available."""
    if not SHARED_TOOLS.is_dir():
        return f"{SHARED_TOOLS} is absent: the real ros2 CLI is not available here"
    if _READY.exists() and _READY.read_text() == _stamp() and ROS2.exists():
        return None
    BASE.mkdir(parents=True, exist_ok=True)
    try:
        if not (VENV / "bin" / "python").exists():
            subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True, capture_output=True, timeout=120)
        site = Path(sysconfig.get_paths()["purelib"])  # the project venv's site-packages
        overlay = next((VENV / "lib").glob("python3*/site-packages"))
        (overlay / "zz_project_venv.pth").write_text(f"import site; site.addsitedir({str(site)!r})\n")
        pip = [str(VENV / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
        subprocess.run(pip + ["--no-deps"] + [str(w) for w in sorted((SHARED_TOOLS / "wheels").glob("*.whl"))],
                       check=True, capture_output=True, timeout=300)
        subprocess.run(pip + ["osrf-pycommon==2.0.2", "lark==1.3.1", "argcomplete", "psutil", "packaging"],
                       check=True, capture_output=True, timeout=300)
        with tempfile.TemporaryDirectory() as work:
            src = Path(work) / "src"
            src.mkdir()
            subprocess.run(["cp", "-r", str(SHARED_TOOLS / "src" / "composition_interfaces"), str(src)], check=True)
            env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix, CMAKE_PREFIX_PATH=sys.prefix)
            colcon = str(Path(sys.executable).parent / "colcon")
            subprocess.run([colcon, "--log-base", f"{work}/log", "build", "--build-base", f"{work}/build",
                            "--install-base", str(WS), "--merge-install", "--cmake-args",
                            f"-DCMAKE_PROJECT_INCLUDE={SHARED_TOOLS / 'cmake' / 'pip_wheel_include_fix.cmake'}",
                            "-DBUILD_TESTING=OFF", "--event-handlers", "console_cohesion-", "summary-"],
                           check=True, capture_output=True, cwd=work, env=env, timeout=600)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, StopIteration) as e:
        out = getattr(e, "stderr", b"") or b""
        return f"installing the ros2 CLI from {SHARED_TOOLS} failed: {e} {out.decode(errors='replace')[-500:]}"
    _READY.write_text(_stamp())
    return None


def cli_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` (a node test environment) extended so that ``ros2`` finds every package."""
    env = dict(env)
    py = next((WS / "lib").glob("python3*/site-packages"), None)
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for extra in (str(ROOT / "install" / "nr_reloc"), str(ROOT / "install" / "nr_reloc_msgs"), str(WS), str(VENV), sys.prefix):
        if extra not in prefixes:
            prefixes.append(extra)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes)
    if py is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(py)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["LD_LIBRARY_PATH"] = os.pathsep.join([str(WS / "lib")] + [p for p in env.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p])
    env["PATH"] = os.pathsep.join([str(VENV / "bin"), env.get("PATH", "")])
    return env


def ros2(args: list[str], env: dict[str, str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``ros2 ARGS`` to its end (killed after ``timeout``); stdout and stderr as text."""
    return subprocess.run([str(ROS2)] + args, env=env, capture_output=True, text=True, timeout=timeout, cwd=str(ROOT))


def stop_daemon(env: dict[str, str]) -> None:
    """Stop the ros2 CLI daemon that ``ros2 topic / param / lifecycle`` start for ``env``'s domain
    (it would otherwise outlive the test)."""
    try:
        ros2(["daemon", "stop"], env, timeout=30)
    except subprocess.TimeoutExpired:
        pass
