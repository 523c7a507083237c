"""nr_reloc.mapping.build_map and the `nr-reloc map` / `nr-reloc demo` commands on a tiny synthetic room."""

import json

import pytest

from nr_reloc.cli import main as cli_main
from nr_reloc.configtools import ConfigError
from nr_reloc.datasets import open_sequence
from nr_reloc.mapdir import MapDirectory
from nr_reloc.mapping import MapBuildConfig, build_map

SPEC = "synthetic:seed=1,path=map,n=8,size=96x72"
TINY = {
    "scene": {"voxel_size_m": 0.04, "sdf_trunc_m": 0.16, "frame_stride": 1, "depth_max_m": 8.0},
    "tree": {"levels": 3, "branching": 4},
    "network": {"n_context": 8, "query_widths": [8], "context_widths": [8, 8], "classifier_widths": [16],
                "hyper_widths": [8], "min_context_points": 2},
    "training": {"frame_step": 1, "stride": 4, "batch_size": 32, "epochs": 1, "steps_per_epoch": 3, "device": "cpu"},
    "leaves": {"frame_stride": 2, "pixel_stride": 4},
}


def test_build_map_writes_every_section(tmp_path):
    report = build_map(open_sequence(SPEC), tmp_path / "m", MapBuildConfig.from_dict(TINY), progress=False)
    md = MapDirectory(tmp_path / "m")
    for section in ("scene", "tree", "routing", "leaves"):
        assert md.has_section(section), section
    assert set(report.seconds) == {"scene", "consistency", "tree", "routing", "leaves"}
    assert report.scene_points > 0 and report.modes > 0
    # the scene records how to reopen the mapping frames
    assert md.section("scene")["source"].startswith("synthetic:")
    # a later run of one stage reuses what the others left
    again = build_map(open_sequence(SPEC), md, MapBuildConfig.from_dict(TINY), stages=("leaves",), progress=False)
    assert set(again.seconds) == {"leaves"} and again.modes == report.modes


def test_config_rejects_unknown_keys_and_stages(tmp_path):
    with pytest.raises(ConfigError, match="tre"):
        MapBuildConfig.from_dict({"tre": {}})
    with pytest.raises(ConfigError, match="unknown map stage"):
        build_map(open_sequence(SPEC), tmp_path / "x", stages=("sceen",))
    bad = tmp_path / "bad.yaml"
    bad.write_text("scene: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        MapBuildConfig.from_yaml(bad)


def test_map_cli_refuses_to_overwrite(tmp_path, capsys):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(json.dumps(TINY))  # JSON is YAML
    out = tmp_path / "m"
    assert cli_main(["map", SPEC, str(out), "--config", str(cfg), "--no-progress", "--stages", "scene"]) == 0
    assert cli_main(["map", SPEC, str(out), "--config", str(cfg), "--no-progress"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    other = tmp_path / "not_a_map"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    assert cli_main(["map", SPEC, str(other), "--config", str(cfg), "--overwrite", "--no-progress"]) == 1
    assert (other / "precious.txt").exists()


def test_shipped_map_configs_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "config"
    for name in ("map_cpu.yaml", "map_demo.yaml"):
        cfg = MapBuildConfig.from_yaml(root / name)
        cfg.network_config(), cfg.training_config()
