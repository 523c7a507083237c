"""``nr-reloc eval`` and ``nr-reloc relocalize`` end to end with the baseline on a tiny 7-Scenes-layout
sequence of the analytic cluttered room (map: TSDF of 8 views; queries: 3 more views)."""

import csv
import json

import numpy as np
import pytest

from nr_reloc.camera import Intrinsics
from nr_reloc.cli import main
from nr_reloc.datasets import open_sequence
from nr_reloc.datasets.imageio import metres_to_depth_raw, write_color, write_depth_raw, write_pose_matrix
from nr_reloc.geometry import se3_exp
from nr_reloc.mapdir import MapDirectory
from nr_reloc.scene import SceneModel, SceneModelConfig
from test_baseline import cluttered_room, look_at, render

INTR = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)


@pytest.fixture(scope="module")
def seq_and_map(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_cli")
    seq = root / "seq"
    seq.mkdir()
    (seq / "camera-intrinsics.txt").write_text("100 0 79.5\n0 100 59.5\n0 0 1\n")
    scene = cluttered_room()
    rng = np.random.default_rng(2)
    poses = []
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        poses.append(look_at(np.array([2 + np.cos(a), 1.5 + 0.8 * np.sin(a), 1.5]), [2 - np.cos(a), 1.5 - 0.8 * np.sin(a), 0.6]))
    for T0 in poses[:3]:
        poses.append(T0 @ se3_exp(np.concatenate([rng.normal(size=3) * 0.1, rng.normal(size=3) * np.radians(5)])))
    for i, T in enumerate(poses):
        depth, normals = render(scene, T, INTR)
        shade = (80 + 150 * np.abs(normals @ np.array([0.3, 0.5, 0.8]))).clip(0, 255).astype(np.uint8)
        write_color(seq / f"frame-{i:06d}.color.png", np.repeat(shade[..., None], 3, axis=-1))
        write_depth_raw(seq / f"frame-{i:06d}.depth.png", metres_to_depth_raw(depth))
        write_pose_matrix(seq / f"frame-{i:06d}.pose.txt", T)
    md = MapDirectory(root / "map", create=True)
    model = SceneModel.fuse(
        open_sequence(str(seq), indices=range(8)), SceneModelConfig(voxel_size_m=0.02, sdf_trunc_m=0.08, frame_stride=1, min_weight=0.0),
        progress=False,
    )
    model.save(md)
    return seq, md.path


def test_eval_cli_writes_every_output(seq_and_map, tmp_path, capsys):
    seq, map_dir = seq_and_map
    out = tmp_path / "out"
    rc = main(["eval", str(map_dir), str(seq), "--frames", "8:11", "--method", "baseline", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| baseline | 3 |" in printed
    s = json.loads((out / "summary.json").read_text())
    assert s["n_frames"] == 3 and s["dcre_depth"] == "rendered"
    assert {"features", "registration", "total"} <= set(s["median_ms"])
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert [r["frame_id"] for r in rows] == ["frame-000008", "frame-000009", "frame-000010"]
    n_sub = len((out / "submission.txt").read_text().splitlines())
    assert n_sub == s["n_success"]
    for name in ("trajectory.png", "error_curves.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_relocalize_cli_json(seq_and_map, capsys):
    seq, map_dir = seq_and_map
    assert main(["relocalize", str(map_dir), str(seq), "--frames", "9", "--method", "baseline", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    d = json.loads(lines[0])
    assert d["frame_id"] == "frame-000009"
    assert d["success"] is True and d["reason"]
    assert "total" in d["timings_ms"]
    # The pose is printed, and it is the one the errors were computed from (the recorded pose of frame 9).
    from nr_reloc.datasets.imageio import read_pose_matrix
    from nr_reloc.geometry import pose_from_quat_trans, rotation_error_deg, translation_error_m

    assert len(d["q_wxyz"]) == 4 and len(d["t"]) == 3 and len(d["position_std_m"]) == 3
    assert d["position_sigma_m"] >= max(d["position_std_m"]) - 1e-9 and d["rotation_sigma_deg"] > 0 and d["uncertain"] in (True, False)
    assert abs(np.linalg.norm(d["q_wxyz"]) - 1.0) < 1e-6
    T = pose_from_quat_trans(np.array(d["q_wxyz"]), np.array(d["t"]))
    gt = read_pose_matrix(seq / "frame-000009.pose.txt")
    assert d["translation_error_m"] == pytest.approx(translation_error_m(T, gt), abs=1e-6)
    assert d["rotation_error_deg"] == pytest.approx(rotation_error_deg(T, gt), abs=1e-3)
    assert d["translation_error_m"] < 0.05 and d["rotation_error_deg"] < 5.0


def test_eval_cli_user_errors_are_one_line(seq_and_map, tmp_path, capsys):
    seq, map_dir = seq_and_map
    empty = MapDirectory(tmp_path / "empty_map", create=True).path
    assert main(["eval", str(empty), str(seq), "--method", "baseline", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "no 'scene' section" in err and "Traceback" not in err
    assert main(["eval", str(map_dir), str(seq), "--frames", "5:x", "--method", "baseline"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert main(["eval", str(map_dir), "--method", "baseline"]) == 2
    assert "exactly one" in capsys.readouterr().err
    assert main(["eval", str(map_dir), str(seq), "--frames", "99", "--method", "baseline"]) == 2
    assert "outside" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("baseline:\n  voxel: 0.1\n")
    assert main(["eval", str(map_dir), str(seq), "--frames", "8", "--method", "baseline", "--config", str(bad)]) == 1
    assert "unknown key" in capsys.readouterr().err


def test_eval_cli_reads_a_converted_bag(seq_and_map, tmp_path):
    from nr_reloc.bags.convert import convert_sequence

    seq, map_dir = seq_and_map
    bag = tmp_path / "query_bag"
    convert_sequence(seq, bag, indices=[8, 9])
    out = tmp_path / "out"
    rc = main(["eval", str(map_dir), "--bag", str(bag), "--frames", "1", "--method", "baseline", "--out", str(out), "--no-progress"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_frames"] == 1 and s["n_with_ground_truth"] == 1  # ground truth read from the bag's pose topic
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 1 and rows[0]["has_ground_truth"] == "1"
