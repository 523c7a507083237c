"""`nr-reloc info` and the mapping camera a map records (warned about when queries use another)."""

import dataclasses
import json
import logging

import pytest

from nr_reloc.cli import main as cli_main
from nr_reloc.datasets import open_sequence
from nr_reloc.pipeline import Relocalizer

from test_mapping import SPEC, TINY  # the tiny synthetic map of the mapping tests


@pytest.fixture(scope="module")
def tiny_map(tmp_path_factory):
    d = tmp_path_factory.mktemp("info")
    cfg = d / "tiny.yaml"
    cfg.write_text(json.dumps(TINY))
    assert cli_main(["map", SPEC, str(d / "m"), "--config", str(cfg), "--no-progress"]) == 0
    return d / "m"


def test_info_describes_the_map(tiny_map, capsys):
    assert cli_main(["info", str(tiny_map), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    k = open_sequence(SPEC)[0].intrinsics
    assert info["intrinsics"] == [dataclasses.asdict(k)]
    assert info["frames_fused"] == 8 and info["source"] == SPEC
    assert info["tree"]["levels"] == 3 and info["tree"]["branching"] == 4 and info["tree"]["nodes"] > 1
    assert info["routing"]["levels"] == 2 and len(info["routing"]["training_accuracy"]) == 2
    assert info["leaves"]["modes"] > 0 and info["disk_bytes"] > 10_000
    assert all(b > a for a, b in zip(info["scene_bounds_min"], info["scene_bounds_max"]))
    assert cli_main(["info", str(tiny_map)]) == 0
    text = capsys.readouterr().out
    assert f"fx {k.fx:.2f}" in text and f"{k.width}x{k.height}" in text
    assert "3 levels x 4-way" in text and "training accuracy" in text


def test_info_on_a_folder_that_is_not_a_map(tmp_path, capsys):
    assert cli_main(["info", str(tmp_path)]) == 1
    assert "not an nr_reloc map directory" in capsys.readouterr().err


def test_other_intrinsics_are_warned_about_once(tiny_map, caplog):
    reloc = Relocalizer.from_map_dir(tiny_map)
    frame = open_sequence("synthetic:seed=1,path=query,n=2,size=96x72")[0]
    with caplog.at_level(logging.WARNING, logger="nr_reloc.pipeline"):
        reloc.relocalize(frame)
    assert not [r for r in caplog.records if "differs" in r.getMessage()]
    other = dataclasses.replace(frame, intrinsics=dataclasses.replace(frame.intrinsics, fx=frame.intrinsics.fx * 1.05))
    with caplog.at_level(logging.WARNING, logger="nr_reloc.pipeline"):
        reloc.relocalize(other)
        reloc.relocalize(other)
    warned = [r.getMessage() for r in caplog.records if "differs" in r.getMessage()]
    assert len(warned) == 1 and "5.0 %" in warned[0]


def test_eval_records_the_query_and_map_cameras(tiny_map, tmp_path):
    out = tmp_path / "report"
    assert cli_main(["eval", str(tiny_map), "synthetic:seed=1,path=query,n=2,size=96x72", "--out", str(out),
                     "--no-progress", "--intrinsics", "90", "90", "47.5", "35.5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    k = open_sequence(SPEC)[0].intrinsics
    assert summary["map_intrinsics"] == [dataclasses.asdict(k)]
    assert summary["query_intrinsics"] == [dict(dataclasses.asdict(k), fx=90.0, fy=90.0)]


def test_convert_a_synthetic_sequence_with_other_intrinsics(tmp_path, capsys):
    bag = tmp_path / "bag"
    assert cli_main(["convert", "synthetic", "seed=1,path=map,n=3,size=96x72", str(bag), "--intrinsics", "80", "81", "47", "35"]) == 0
    seq = open_sequence(bag)
    assert len(seq) == 3 and all(f.has_pose for f in seq)
    assert (seq[1].intrinsics.fx, seq[1].intrinsics.fy, seq[1].intrinsics.cx) == (80.0, 81.0, 47.0)
    assert cli_main(["convert", "synthetic", "seed=1,path=map,n=3,size=96x72", str(tmp_path / "b2"), "--depth-scale", "1000"]) == 1
    assert "stores depth in metres" in capsys.readouterr().err


def test_info_shows_both_consistency_spreads(tiny_map):
    from nr_reloc.confidence import MapConsistency
    from nr_reloc.mapinfo import format_map_info, map_info

    c = MapConsistency(12, 12, (0.01, 0.02, 0.005), (0.5, 0.4, 0.3), stretch_position_sigma_m=(0.03, 0.01, 0.005),
                       stretch_rotation_sigma_deg=(0.2, 0.8, 0.3), stretch_frames=9)
    info = map_info(tiny_map)
    text = format_map_info({**info, "consistency": c.to_dict()})
    assert "12 held-out frames: 1.0 / 2.0 / 0.5 cm" in text
    assert "against the other stretches of the path (9 frames): 3.0 / 1.0 / 0.5 cm, 0.20 / 0.80 / 0.30 deg" in text
    older = {k: v for k, v in c.to_dict().items() if not k.startswith("stretch_")}
    assert "other stretches" not in format_map_info({**info, "consistency": older})
