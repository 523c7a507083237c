"""A running reloc_node (test-double solver or the installed executable) with a probe, as a
pytest fixture, and helpers to publish frames of the coordinate-coloured room."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bench.node_rig import coord_room
from bench.node_rig.ros_procs import HELPERS, INSTALLED_NODE, ROOT, RosProbe, Spawned, new_domain_id, node_command, ros_env

from nr_reloc.mapdir import MapDirectory
from nr_reloc import rosmsg as conv

PARAMS = ROOT / "config" / "reloc_node.yaml"  # the source-tree copy (share/ updates only on rebuild)
NODE_START_S = 30.0


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


@pytest.fixture
def map_stub(tmp_path) -> Path:
    """An empty but valid map directory (the double solver does not read it)."""
    MapDirectory(tmp_path / "map", create=True)
    return tmp_path / "map"


class Running:
    """A double-solver node + probe on a fresh domain; everything is stopped by pid at the end."""

    def __init__(self, tmp_path: Path, map_dir: Path, params: list[str], delay_s: float = 0.0, real: bool = False,
                 uncertain_every: int = 0):
        self.tmp = tmp_path
        self.domain = new_domain_id()
        self.env = ros_env(self.domain)
        if real and not INSTALLED_NODE.exists():
            pytest.fail(f"installed executable {INSTALLED_NODE.relative_to(ROOT)} missing (colcon build first)")
        cmd = node_command(PARAMS, ["-p", f"map_dir:={map_dir}"] + params, double=not real, delay_s=delay_s,
                           uncertain_every=uncertain_every)
        self.node = Spawned(cmd, self.env, tmp_path / "node.log")
        self.extra: list[Spawned] = []
        self.probe = RosProbe(self.domain)
        if not self.probe.wait_for_node(NODE_START_S):
            self.close()
            pytest.fail(f"node did not come up:\n{self.node.output()}")

    def spawn(self, cmd: list[str], name: str) -> Spawned:
        p = Spawned(cmd, self.env, self.tmp / f"{name}.log")
        self.extra.append(p)
        return p

    def close(self) -> int:
        for p in self.extra:
            p.stop(timeout=5)
        self.probe.close()
        return self.node.stop(timeout=15)


@pytest.fixture
def running(tmp_path, map_stub):
    started: list[Running] = []

    def start(params: list[str] = (), delay_s: float = 0.0, map_dir: Path | None = None, uncertain_every: int = 0) -> Running:
        r = Running(tmp_path, map_dir or map_stub, list(params), delay_s, real=map_dir is not None,
                    uncertain_every=uncertain_every)
        started.append(r)
        return r

    yield start
    for r in started:
        if r.node.running():
            r.close()


def frame_messages(T: np.ndarray, stamp, color_encoding="bgr8", depth_encoding="16UC1", frame_id="cam_optical"):
    f = coord_room.make_frame(T)
    c = conv.color_to_image(f.color, color_encoding, stamp=stamp, frame_id=frame_id)
    d = conv.depth_to_image(f.depth, depth_encoding, stamp=stamp, frame_id=frame_id)
    info = conv.camera_info_from_intrinsics(f.intrinsics, stamp=stamp, frame_id=frame_id)
    return c, d, info


def call_while_publishing(probe: RosProbe, client, request, make_msgs, timeout: float, period: float = 0.1):
    """Call a service and publish frames from ``make_msgs(k)`` until the answer comes."""
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda _f: done.set())
    k = 0
    end = time.monotonic() + timeout
    while not done.is_set() and time.monotonic() < end:
        msgs = make_msgs(k)
        if msgs is not None:
            c, d, info = msgs
            if info is not None:
                probe.info_pub.publish(info)
            probe.color_pub.publish(c)
            probe.depth_pub.publish(d)
        k += 1
        done.wait(period)
    return future.result() if done.is_set() else None


def run_installed(args: list[str], tmp_path: Path, timeout: float = 30.0) -> tuple[int | None, str]:
    """Run the installed reloc_node with ``args`` (after --ros-args) to its exit: (rc or None, output)."""
    if not INSTALLED_NODE.exists():
        pytest.fail(f"installed executable {INSTALLED_NODE.relative_to(ROOT)} missing (colcon build first)")
    p = Spawned([str(INSTALLED_NODE), "--ros-args"] + args, ros_env(new_domain_id()), tmp_path / "startup.log")
    rc = p.wait(timeout)
    if rc is None:
        p.stop(timeout=5)
    return rc, p.output()


@pytest.fixture(scope="module")
def tiny_map(request, tmp_path_factory) -> Path:
    """A real map of the synthetic room (scene + tree + routing + leaves), built once and cached
    under .pytest_cache keyed by the code of the stages that write it (nr_reloc.mapcache)."""
    from bench.tiny_map import build_tiny_map, library_ready

    from nr_reloc.mapcache import cached_map, map_build_key

    why = library_ready()
    if why:
        pytest.fail(why)
    cache_provider = getattr(request.config, "cache", None)  # None under -p no:cacheprovider
    cache = Path(cache_provider.mkdir("nr_reloc_node_tiny_map")) if cache_provider else tmp_path_factory.mktemp("tiny_map")
    target = cache / "map"
    cached_map(target, map_build_key(extra_files=[ROOT / "bench" / "tiny_map.py"]), build_tiny_map)
    return target


@pytest.fixture(scope="module")
def good_frame_indices(tiny_map) -> list[int]:
    """Mapping frames the tiny map's Relocalizer solves correctly (cached beside the map)."""
    import json

    from bench.tiny_map import relocalizable_frames

    f = tiny_map / "node_test_good_frames.json"
    if not f.exists():
        f.write_text(json.dumps(relocalizable_frames(tiny_map)))
    good = json.loads(f.read_text())
    if len(good) < 2:
        pytest.fail(f"the tiny map relocalizes only frames {good} of its own mapping trajectory correctly")
    return good
