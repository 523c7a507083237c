"""The real ROS 2 Jazzy command line (``ros2 launch / lifecycle / param / service / topic``) and
the real tf2 stack (``tf2_ros``) for benches and tests, installed from ``../shared/ros2-tools``
(wheels + package sources) into the build tree, never into the project's virtual environment.

``build/ros2-tools/venv`` is a virtual environment of its own that sees the project's packages
(a ``.pth`` adds the project venv's site-packages) and holds only the CLI wheels;
``build/ros2-tools/ws`` is the colcon install space of every package under the shared ``src/``
(composition_interfaces, which launch_ros imports, and tf2, tf2_msgs, tf2_py, tf2_ros_py). The
same steps as the shared folder's install.sh, with the project venv on AMENT_PREFIX_PATH while
building. :func:`tf2_env` gives a process environment in which ``import tf2_ros`` works;
:func:`load_tf2_ros` makes it work in the calling process.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

from bench.node_rig.ros_procs import ROOT

SHARED_TOOLS = ROOT.parent / "shared" / "ros2-tools"
BASE = ROOT / "build" / "ros2-tools"
VENV = BASE / "venv"
WS = BASE / "ws"
ROS2 = VENV / "bin" / "ros2"
_READY = BASE / ".ready"


def _sources() -> list[Path]:
    """The package folders under the shared ``src/`` (each one a colcon package)."""
    return sorted(p for p in (SHARED_TOOLS / "src").iterdir() if (p / "package.xml").exists())


def _stamp() -> str:
    """What an install was made from: the wheels and the source packages (with their package.xml)."""
    wheels = sorted(p.name for p in (SHARED_TOOLS / "wheels").glob("*.whl"))
    sources = [f"{p.name} {(p / 'package.xml').stat().st_size}" for p in _sources()]
    return "\n".join(wheels + sources)


def ensure_installed() -> str | None:
    """Install the CLI and build the shared sources once (about a minute on 2 cores);
    None when ready, else why it is not available."""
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
            subprocess.run(["cp", "-r"] + [str(p) for p in _sources()] + [str(src)], check=True)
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


def _prepend(env: dict[str, str], name: str, *paths: str) -> None:
    old = [p for p in env.get(name, "").split(os.pathsep) if p and p not in paths]
    env[name] = os.pathsep.join(list(paths) + old)


def tf2_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` extended so that a Python process started with it imports ``tf2_ros`` (and the
    tf2_msgs types) from the install space: its site-packages, its libraries, its prefix."""
    env = dict(env)
    py = next((WS / "lib").glob("python3*/site-packages"), None)
    if py is not None:
        _prepend(env, "PYTHONPATH", str(py))
    _prepend(env, "LD_LIBRARY_PATH", str(WS / "lib"))
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes + [str(WS)] * (str(WS) not in prefixes))
    return env


def load_tf2_ros():
    """``tf2_ros`` in this process from the install space built by :func:`ensure_installed` (which
    must have succeeded). Processes started afterwards inherit the environment (see :func:`tf2_env`).

    A shared library's dependencies are found on the LD_LIBRARY_PATH the process started with, so
    the install space's libraries are loaded by full path first (their sonames then resolve);
    type-support libraries are looked up by name on LD_LIBRARY_PATH at run time, which is set here.
    """
    import ctypes
    import importlib

    os.environ.update(tf2_env(dict(os.environ)))
    py = next((WS / "lib").glob("python3*/site-packages"))
    if str(py) not in sys.path:
        sys.path.insert(0, str(py))
    pending = sorted((WS / "lib").glob("lib*.so"))
    for _ in range(len(pending)):  # in dependency order: retry what needs a library not loaded yet
        failed = []
        for lib in pending:
            try:
                ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
            except OSError:
                failed.append(lib)
        if not failed or len(failed) == len(pending):
            break
        pending = failed
    importlib.invalidate_caches()
    return importlib.import_module("tf2_ros")


def cli_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` (a node test environment) extended so that ``ros2`` finds every package."""
    env = tf2_env(env)
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for extra in (str(ROOT / "install" / "nr_reloc"), str(ROOT / "install" / "nr_reloc_msgs"), str(VENV), sys.prefix):
        if extra not in prefixes:
            prefixes.append(extra)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes)
    _prepend(env, "PATH", str(VENV / "bin"))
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
