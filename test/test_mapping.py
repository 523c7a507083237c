"""nr_reloc.mapping.build_map and the `nr-reloc map` / `nr-reloc demo` commands on a tiny synthetic room."""

import json

import pytest

from nr_reloc.cli import main as cli_main
from nr_reloc.config import ConfigError
from nr_reloc.datasets import open_sequence
from nr_reloc.mapdir import MapDirectory
from nr_reloc.mapping import MapBuildConfig, build_map

from bench.fault_inputs import SPEC, TINY  # the tiny map the fault matrix builds too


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


@pytest.mark.parametrize("name", ["map_cpu.yaml", "map_demo.yaml"])
def test_shipped_map_configs_load(name):
    """Every value written in a shipped file reaches the config the stages read, and differs from
    the default wherever the file sets something else (a key silently ignored would fail here)."""
    import dataclasses
    from pathlib import Path

    import yaml

    path = Path(__file__).resolve().parents[1] / "config" / name
    raw = yaml.safe_load(path.read_text())
    cfg = MapBuildConfig.from_yaml(path)
    default = MapBuildConfig()
    assert raw, name
    overrides = 0
    for section, value in raw.items():
        got = getattr(cfg, section)
        if dataclasses.is_dataclass(got):
            for key, v in value.items():
                assert getattr(got, key) == (tuple(v) if isinstance(v, list) else v), f"{name}: {section}.{key}"
                overrides += getattr(got, key) != getattr(getattr(default, section), key)
        else:
            assert got == value, f"{name}: {section}"
    net, train = cfg.network_config(), cfg.training_config()
    for key, v in raw.get("network", {}).items():
        assert getattr(net, key) == v, f"{name}: network.{key}"
    for key, v in raw.get("training", {}).items():
        assert getattr(train, key) == v, f"{name}: training.{key}"
    assert net.n_context > 0 and train.epochs > 0
    if name == "map_demo.yaml":
        # the demo's smaller, faster map: coarser voxels, every frame fused, its own schedule
        assert overrides >= 4 and cfg.scene.voxel_size_m == 0.02 and train.epochs == 8 and train.steps_per_epoch == 400


def test_cached_maps_are_rebuilt_when_code_or_settings_change(tmp_path):
    from nr_reloc.mapcache import cached_map, map_build_key, stored_key

    builds = []

    def build(path):
        builds.append(path.name)
        (path / "content.txt").write_text(str(len(builds)))

    key = map_build_key({"tree": {"levels": 3}})
    assert key == map_build_key({"tree": {"levels": 3}}) != map_build_key({"tree": {"levels": 4}})
    code = tmp_path / "builder.py"
    code.write_text("a = 1\n")
    with_code = map_build_key({"tree": {"levels": 3}}, extra_files=[code])
    code.write_text("a = 2\n")
    assert map_build_key({"tree": {"levels": 3}}, extra_files=[code]) not in (with_code, key)

    target = tmp_path / "cache" / "map"
    assert cached_map(target, key, build) is False and builds == ["map.building"]
    assert cached_map(target, key, build) is True and len(builds) == 1 and stored_key(target) == key
    other = map_build_key({"tree": {"levels": 4}})
    assert cached_map(target, other, build) is False and (target / "content.txt").read_text() == "2"

    def interrupted(path):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cached_map(target, key, interrupted)
    assert stored_key(target) != key  # a half-built map is never taken for the finished one
    assert cached_map(target, key, build) is False and (target / "content.txt").read_text() == "3"


def test_map_settings_leave_out_the_consistency_section_of_maps_built_without_it():
    from nr_reloc.mapcache import map_build_key, map_settings
    from nr_reloc.mapping import MapBuildConfig

    a, b = MapBuildConfig(), MapBuildConfig()
    b.consistency.frame_step = a.consistency.frame_step + 1
    assert "consistency" in map_settings(a) and "consistency" not in map_settings(a, consistency=False)
    assert map_build_key(map_settings(a, consistency=False)) == map_build_key(map_settings(b, consistency=False))
    assert map_build_key(map_settings(a)) != map_build_key(map_settings(b))
    b.tree.levels = a.tree.levels + 1  # every other section still counts
    assert map_build_key(map_settings(a, consistency=False)) != map_build_key(map_settings(b, consistency=False))


def test_the_same_frames_build_the_same_map(tmp_path):
    """Two builds of one room give the same partition, routing weights and leaf modes, bit for bit:
    a figure measured on a map is reproduced by building it again. (The scene model's points come
    out of the multi-threaded extraction as the same set in another order, which no later stage
    follows.)"""
    import numpy as np
    import torch

    from nr_reloc.routing import load_checkpoint

    dirs = []
    for k in range(2):
        torch.manual_seed(1234 + k)  # the build must not depend on the caller's global seed
        build_map(open_sequence(SPEC), tmp_path / f"m{k}", MapBuildConfig.from_dict(TINY), progress=False)
        dirs.append(MapDirectory(tmp_path / f"m{k}"))
    a, b = dirs

    def arrays(md, section, name):
        with np.load(md.section_dir(section) / name) as z:
            return {k: z[k] for k in z.files}

    for section, name in (("tree", "tree.npz"), ("leaves", "leaf_modes.npz")):
        x, y = arrays(a, section, name), arrays(b, section, name)
        assert x.keys() == y.keys()
        for k in x:
            assert np.array_equal(x[k], y[k]), f"{section}/{name}: {k}"
    pa, pb = arrays(a, "scene", "points.npz"), arrays(b, "scene", "points.npz")
    rows = [np.concatenate([p["points"], p["normals"], p["colors"].astype(np.float32)], axis=1) for p in (pa, pb)]
    assert np.array_equal(*(r[np.lexsort(r.T[::-1])] for r in rows))
    assert a.section("routing")["levels"] == b.section("routing")["levels"]
    for name in a.section("routing")["levels"]:
        wa = load_checkpoint(a.section_dir("routing") / name)["model"]
        wb = load_checkpoint(b.section_dir("routing") / name)["model"]
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa), name
