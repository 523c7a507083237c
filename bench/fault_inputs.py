"""Inputs of bench/bench_faults.py: the tiny map, sequences and bag every case starts from, and their
damaged copies (map sections, bag chunks). The fault tests (test/fault_helpers.py) build theirs with
the same functions."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

#: the tiny map's mapping frames and settings (a MapBuildConfig dict, the one of the mapping tests)
SPEC = "synthetic:seed=1,path=map,n=8,size=96x72"
TINY = {
    "scene": {"voxel_size_m": 0.04, "sdf_trunc_m": 0.16, "frame_stride": 1, "depth_max_m": 8.0},
    "tree": {"levels": 3, "branching": 4},
    "network": {"n_context": 8, "query_widths": [8], "context_widths": [8, 8], "classifier_widths": [16],
                "hyper_widths": [8], "min_context_points": 2},
    "training": {"frame_step": 1, "stride": 4, "batch_size": 32, "epochs": 1, "steps_per_epoch": 3, "device": "cpu"},
    "leaves": {"frame_stride": 2, "pixel_stride": 4},
}


def build_tiny_map(map_dir: Path, spec: str = SPEC, **training) -> Path:
    """A complete tiny map (all four sections) of the synthetic room, in about 5 s."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    cfg = {**TINY, "training": {**TINY["training"], **training}}
    build_map(open_sequence(spec), map_dir, MapBuildConfig.from_dict(cfg), source=spec, progress=False)
    return map_dir


def write_seven_scenes(root: Path, n: int = 8, size: str = "96x72", distinct: int | None = None) -> Path:
    """A 7-Scenes-layout directory (PNG colour, mm depth PNG, pose text) of the synthetic room's mapping
    path; with ``distinct`` only that many frames are rendered and the rest are copies (fast to write
    many large frames)."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.datasets.imageio import metres_to_depth_raw, write_color, write_depth_raw, write_pose_matrix

    root.mkdir(parents=True, exist_ok=True)
    k = n if distinct is None else min(n, distinct)
    seq = open_sequence(f"synthetic:seed=1,path=map,n={k},size={size}")
    K = seq[0].intrinsics
    np.savetxt(root / "camera-intrinsics.txt", np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]]))
    for i in range(k):
        f = seq[i]
        write_color(root / f"frame-{i:06d}.color.png", f.color)
        write_depth_raw(root / f"frame-{i:06d}.depth.png", metres_to_depth_raw(f.depth))
        write_pose_matrix(root / f"frame-{i:06d}.pose.txt", f.T_world_cam)
    for i in range(k, n):
        for kind in ("color.png", "depth.png", "pose.txt"):
            shutil.copyfile(root / f"frame-{i % k:06d}.{kind}", root / f"frame-{i:06d}.{kind}")
    return root


def tree_snapshot(path: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``path`` (to show a directory was not touched)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def write_yaml(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


def prepare(work: Path) -> dict[str, Path]:
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    p = {"map": build_tiny_map(work / "map", epochs=2), "seq": write_seven_scenes(work / "seq", n=8)}
    p["tiny_yaml"] = write_yaml(work / "tiny.yaml", TINY)
    p["long_seq"] = write_seven_scenes(work / "long_seq", n=300, size="320x240", distinct=4)
    from nr_reloc.bags.convert import write_bag
    from nr_reloc.datasets import open_sequence

    p["bag"] = work / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=40,size=160x120"), p["bag"], progress=False)
    return p


def copy(src: Path, dst: Path) -> Path:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    return dst


def rewrite_npz(f: Path, **changes) -> None:
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update({k: (v(arrays[k]) if callable(v) else v) for k, v in changes.items()})
    np.savez(f, **arrays)


def damaged_maps(work: Path, good: Path) -> list[tuple[str, Path, str]]:
    """(case name, damaged map, file the error must name)."""
    import torch

    out = []

    def make(name, fn, needle):
        m = copy(good, work / f"dmg_{name}")
        fn(m)
        out.append((name, m, needle))

    make("leaves_zero_bytes", lambda m: (m / "leaves/leaf_modes.npz").write_bytes(b""), "leaf_modes.npz")
    make("tree_truncated", lambda m: (m / "tree/tree.npz").write_bytes((m / "tree/tree.npz").read_bytes()[:700]),
         "tree.npz")
    make("tree_wrong_shapes", lambda m: rewrite_npz(m / "tree/tree.npz", children=lambda c: c[:, :-1]), "tree.npz")
    make("leaves_nan_means", lambda m: rewrite_npz(m / "leaves/leaf_modes.npz", means=lambda a: np.full_like(a, np.nan)),
         "leaf_modes.npz")
    make("leaves_nan_covariances", lambda m: rewrite_npz(m / "leaves/leaf_modes.npz",
                                                         covariances=lambda a: np.full_like(a, np.nan)), "leaf_modes.npz")

    def fewer_leaves(m):
        f = m / "leaves/leaf_modes.npz"
        with np.load(f) as z:
            n = int(z["leaf_offsets"][-4])
        rewrite_npz(f, leaf_offsets=lambda a: a[:-3], leaf_point_counts=lambda a: a[:-3], uninformative=lambda a: a[:-3],
                    means=lambda a: a[:n], covariances=lambda a: a[:n], weights=lambda a: a[:n], support=lambda a: a[:n])

    make("leaf_ids_vs_tree", fewer_leaves, "leaf_modes.npz")

    def branching(m):
        f = m / "routing/level_1.pt"
        ck = torch.load(f, weights_only=True)
        ck["branching"] *= 2
        torch.save(ck, f)

    make("branching_vs_networks", branching, "level_1.pt")

    def nan_weights(m):
        f = m / "routing/level_0.pt"
        ck = torch.load(f, weights_only=True)
        k = next(k for k, v in ck["model"].items() if v.is_floating_point())
        ck["model"][k] = torch.full_like(ck["model"][k], float("nan"))
        torch.save(ck, f)

    make("network_nan_weights", nan_weights, "level_0.pt")

    def pickle_checkpoint(m):
        import pickle

        class Evil:
            def __reduce__(self):
                return (os.system, ("touch pwned",))

        (m / "routing/level_0.pt").write_bytes(pickle.dumps({"x": Evil()}))

    make("checkpoint_executing_pickle", pickle_checkpoint, "level_0.pt")
    make("manifest_missing", lambda m: (m / "manifest.json").unlink(), "manifest.json")

    def version(m):
        d = json.loads((m / "manifest.json").read_text())
        d["format_version"] = 99
        (m / "manifest.json").write_text(json.dumps(d))

    make("manifest_format_version", version, "manifest.json")
    make("scene_points_missing", lambda m: (m / "scene/points.npz").unlink(), "points.npz")
    return out


def damage_bag(src: Path, dst: Path, how: str) -> Path:
    copy(src, dst)
    m = next(dst.glob("*.mcap"))
    data = bytearray(m.read_bytes())
    if how == "garbage":
        mid = len(data) // 2
        data[mid:mid + 65536] = np.random.default_rng(0).integers(0, 256, 65536, dtype=np.uint8).tobytes()
    elif how == "flip":
        data[len(data) // 3] ^= 0x04
    elif how == "truncate":
        data = data[: len(data) // 2]
    m.write_bytes(bytes(data))
    return dst
