"""Faults of maps and training (fault matrix cases 5-9): nothing a bad input, a damaged file or an interruption does
may lose a working map, and every damaged section is refused at load with its file named."""

import shutil

import numpy as np
import pytest

from fault_helpers import SPEC, TINY, build_tiny_map, tree_snapshot, write_config, write_seven_scenes
from nr_reloc.cli import main
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.mapping import MapBuildConfig


@pytest.fixture(scope="module")
def tiny_map(tmp_path_factory):
    """A complete tiny map (training schedule 2 epochs x 3 steps, recorded in its checkpoints)."""
    return build_tiny_map(tmp_path_factory.mktemp("fault_maps") / "map", epochs=2)


def copy_map(src, dst):
    shutil.copytree(src, dst)
    return dst


def leftovers(parent, name):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}."))


# ---------------------------------------------------------------------- case 5
def test_fault_5_map_overwrite_never_loses_the_old_map(tiny_map, tmp_path, capsys):
    out = copy_map(tiny_map, tmp_path / "m")
    before = tree_snapshot(out)
    cfg = write_config(tmp_path / "tiny.yaml")
    # a sequence that does not exist
    assert main(["map", str(tmp_path / "no_such_seq"), str(out), "--config", str(cfg), "--overwrite", "--no-progress"]) == 1
    assert tree_snapshot(out) == before
    # a bad config (found only at the routing stage before)
    bad = write_config(tmp_path / "bad.yaml", {**TINY, "training": {"epochs": "x"}})
    assert main(["map", SPEC, str(out), "--config", str(bad), "--overwrite", "--no-progress"]) == 1
    assert "epochs" in capsys.readouterr().err
    assert tree_snapshot(out) == before
    # a sequence whose 6th frame is unreadable: the build fails midway, in scene fusion
    seq = write_seven_scenes(tmp_path / "seq", n=8)
    (seq / "frame-000005.color.png").write_bytes(b"not a png")
    assert main(["map", str(seq), str(out), "--config", str(cfg), "--overwrite", "--no-progress"]) == 1
    assert "frame-000005.color.png" in capsys.readouterr().err
    assert tree_snapshot(out) == before
    assert leftovers(tmp_path, "m") == []
    # a good rebuild replaces the map, and leaves nothing beside it
    (seq / "frame-000005.color.png").unlink()
    shutil.copyfile(seq / "frame-000004.color.png", seq / "frame-000005.color.png")
    assert main(["map", str(seq), str(out), "--config", str(cfg), "--overwrite", "--no-progress"]) == 0
    assert tree_snapshot(out) != before
    assert leftovers(tmp_path, "m") == []


# ---------------------------------------------------------------------- case 6
def checkpoints(md_path):
    return {p.name: p.read_bytes() for p in sorted((md_path / "routing").glob("*.pt"))}


def test_fault_6_resume_continues_the_recorded_schedule(tiny_map, tmp_path, capsys):
    from nr_reloc.routing import load_checkpoint

    m = copy_map(tiny_map, tmp_path / "m")
    before = checkpoints(m)
    # no flags: the schedule of the checkpoints (2 x 3), nothing left to train
    assert main(["train", str(m), "--resume", "--device", "cpu"]) == 0
    assert capsys.readouterr().out.count("already trained") == 2
    assert checkpoints(m) == before
    # another schedule needs --change-schedule
    assert main(["train", str(m), "--resume", "--epochs", "3", "--device", "cpu"]) == 1
    err = capsys.readouterr().err
    assert "--change-schedule" in err and "level_0.pt" in err
    assert checkpoints(m) == before
    # other training settings than the checkpoint's are refused
    assert main(["train", str(m), "--resume", "--frame-step", "2", "--device", "cpu"]) == 1
    assert "frame_step 1 -> 2" in capsys.readouterr().err
    assert checkpoints(m) == before
    # with the flag, one more epoch per level
    assert main(["train", str(m), "--resume", "--epochs", "3", "--change-schedule", "--device", "cpu"]) == 0
    ck = load_checkpoint(m / "routing" / "level_0.pt")
    assert ck["epoch"] == 2 and ck["complete"] and ck["epochs"] == 3


def test_fault_6_map_resume_checks_the_schedule_too(tiny_map, tmp_path, capsys):
    m = copy_map(tiny_map, tmp_path / "m")
    before = checkpoints(m)
    longer = write_config(tmp_path / "longer.yaml", {**TINY, "training": {**TINY["training"], "epochs": 3}})
    args = ["map", SPEC, str(m), "--config", str(longer), "--stages", "routing", "--resume", "--no-progress"]
    assert main(args) == 1
    assert "--change-schedule" in capsys.readouterr().err
    assert checkpoints(m) == before
    assert main(args + ["--change-schedule"]) == 0
    from nr_reloc.routing import load_checkpoint

    assert load_checkpoint(m / "routing" / "level_1.pt")["epoch"] == 2


def test_fault_6_an_interrupted_level_never_replaces_a_complete_one(tiny_map, tmp_path, monkeypatch):
    from nr_reloc.training import loop  # train_tree saves through the loop module's save_checkpoint
    from nr_reloc.datasets import open_sequence
    from nr_reloc.partition import SpacePartitionTree
    from nr_reloc.pipeline import Relocalizer

    m = copy_map(tiny_map, tmp_path / "m")
    md = MapDirectory(m)
    cfg = MapBuildConfig.from_dict({**TINY, "training": {**TINY["training"], "epochs": 4}})
    real_save = loop.save_checkpoint

    def save_then_stop(path, payload):
        real_save(path, payload)
        if not payload["complete"]:
            raise KeyboardInterrupt  # Ctrl-C right after the first unfinished epoch was written

    monkeypatch.setattr(loop, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        loop.train_tree(open_sequence(SPEC), SpacePartitionTree.load(md), md, cfg.network_config(),
                        cfg.training_config(), resume=True, change_schedule=True, progress=False)
    monkeypatch.setattr(loop, "save_checkpoint", real_save)
    Relocalizer.from_map_dir(m)  # the complete checkpoints are still in place: the map loads
    assert (m / "routing" / "level_0.partial.pt").exists()
    # resuming goes on from the unfinished epoch and then replaces the level
    res = loop.train_tree(open_sequence(SPEC), SpacePartitionTree.load(md), md, cfg.network_config(),
                          cfg.training_config(), resume=True, change_schedule=True, progress=False)
    assert [r.epochs for r in res] == [4, 4]
    assert loop.load_checkpoint(m / "routing" / "level_0.pt")["epoch"] == 3
    assert not list((m / "routing").glob("*.partial.pt"))


def test_fault_6_a_shorter_schedule_than_an_unfinished_level_reached_keeps_what_was_trained(tiny_map, tmp_path,
                                                                                           monkeypatch):
    from nr_reloc.training import loop
    from nr_reloc.datasets import open_sequence
    from nr_reloc.partition import SpacePartitionTree
    from nr_reloc.pipeline import Relocalizer

    m = copy_map(tiny_map, tmp_path / "m")
    md = MapDirectory(m)
    long = MapBuildConfig.from_dict({**TINY, "training": {**TINY["training"], "epochs": 6}})
    real_save = loop.save_checkpoint
    saved = []

    def stop_after_three_epochs(path, payload):
        real_save(path, payload)
        saved.append(payload["epoch"])
        if payload["epoch"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(loop, "save_checkpoint", stop_after_three_epochs)
    with pytest.raises(KeyboardInterrupt):
        loop.train_tree(open_sequence(SPEC), SpacePartitionTree.load(md), md, long.network_config(),
                        long.training_config(), resume=True, change_schedule=True, progress=False)
    monkeypatch.setattr(loop, "save_checkpoint", real_save)
    assert (m / "routing" / "level_0.partial.pt").exists()
    # Resumed with 2 epochs per level: level 1 has trained 3 (unfinished), level 2 its 2.
    short = MapBuildConfig.from_dict({**TINY, "training": {**TINY["training"], "epochs": 2}})
    res = loop.train_tree(open_sequence(SPEC), SpacePartitionTree.load(md), md, short.network_config(),
                          short.training_config(), resume=True, change_schedule=True, progress=False)
    assert res[0].skipped and res[0].epochs == 3 and np.isfinite(res[0].final_loss)
    ck = loop.load_checkpoint(m / "routing" / "level_0.pt")
    assert ck["complete"] and ck["epochs"] == 3 and ck["epoch"] == 2
    assert not list((m / "routing").glob("*.partial.pt"))
    Relocalizer.from_map_dir(m)
    # The CLI takes the same path without a traceback.
    assert main(["train", str(m), "--resume", "--epochs", "2", "--change-schedule", "--device", "cpu"]) == 0


# ---------------------------------------------------------------------- case 7
def test_fault_7_train_refuses_a_folder_that_is_not_a_map(tmp_path, capsys):
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"\xff\xd8 keep me")
    assert main(["train", str(other), "--sequence", SPEC, "--device", "cpu"]) == 1
    assert "not an nr_reloc map directory" in capsys.readouterr().err
    assert sorted(p.name for p in other.iterdir()) == ["holiday.jpg"]
    # a path that does not exist is not created without mapping frames
    assert main(["train", str(tmp_path / "typo"), "--device", "cpu"]) == 1
    assert "--sequence" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()
    # nor with a sequence that cannot be opened
    assert main(["train", str(tmp_path / "new"), "--sequence", str(tmp_path / "nothing"), "--device", "cpu"]) == 1
    assert not (tmp_path / "new").exists()


# ---------------------------------------------------------------------- case 8
def _damage_zero_leaves(m):
    (m / "leaves" / "leaf_modes.npz").write_bytes(b"")
    return "leaf_modes.npz"


def _damage_truncated_tree(m):
    f = m / "tree" / "tree.npz"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    return "tree.npz"


def _rewrite_npz(f, **changes):
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(f, **arrays)


def _damage_tree_shapes(m):
    f = m / "tree" / "tree.npz"
    with np.load(f) as z:
        children = z["children"]
    _rewrite_npz(f, children=children[:, :-1])
    return "tree.npz"


def _damage_tree_links(m):
    f = m / "tree" / "tree.npz"
    with np.load(f) as z:
        parent = z["parent"].copy()
    parent[-1] = len(parent) + 5
    _rewrite_npz(f, parent=parent)
    return "tree.npz"


def _damage_nan_means(m):
    f = m / "leaves" / "leaf_modes.npz"
    with np.load(f) as z:
        means = z["means"]
    _rewrite_npz(f, means=np.full_like(means, np.nan))
    return "leaf_modes.npz"


def _damage_nan_covariances(m):
    f = m / "leaves" / "leaf_modes.npz"
    with np.load(f) as z:
        cov = z["covariances"]
    _rewrite_npz(f, covariances=np.full_like(cov, np.nan))
    return "leaf_modes.npz"


def _damage_leaf_ids(m):
    # leaf modes of a tree with fewer nodes than the map's
    f = m / "leaves" / "leaf_modes.npz"
    with np.load(f) as z:
        off, upc, unf = z["leaf_offsets"], z["leaf_point_counts"], z["uninformative"]
    _rewrite_npz(f, leaf_offsets=off[:-3], leaf_point_counts=upc[:-3], uninformative=unf[:-3],
                 **{k: v for k, v in _truncated_modes(f, int(off[-4])).items()})
    return "leaf_modes.npz"


def _truncated_modes(f, n):
    with np.load(f) as z:
        return {k: z[k][:n] for k in ("means", "covariances", "weights", "support")}


def _damage_branching(m):
    import torch

    f = m / "routing" / "level_1.pt"
    ck = torch.load(f, weights_only=True)
    ck["branching"] = ck["branching"] * 2
    torch.save(ck, f)
    return "level_1.pt"


def _damage_networks_vs_levels(m):
    import json

    f = m / "manifest.json"
    d = json.loads(f.read_text())
    d["sections"]["routing"]["levels"] = d["sections"]["routing"]["levels"][:-1]
    f.write_text(json.dumps(d))
    return "manifest.json"


def _damage_nan_weights(m):
    import torch

    f = m / "routing" / "level_0.pt"
    ck = torch.load(f, weights_only=True)
    k = next(k for k, v in ck["model"].items() if v.is_floating_point())
    ck["model"][k] = torch.full_like(ck["model"][k], float("nan"))
    torch.save(ck, f)
    return "level_0.pt"


def _damage_scene_points(m):
    f = m / "scene" / "points.npz"
    with np.load(f) as z:
        pts = z["points"].copy()
    pts[0] = np.nan
    _rewrite_npz(f, points=pts)
    return "points.npz"


DAMAGES = [_damage_zero_leaves, _damage_truncated_tree, _damage_tree_shapes, _damage_tree_links, _damage_nan_means,
           _damage_nan_covariances, _damage_leaf_ids, _damage_branching, _damage_networks_vs_levels, _damage_nan_weights, _damage_scene_points]


@pytest.mark.parametrize("damage", DAMAGES, ids=[d.__name__[len("_damage_"):] for d in DAMAGES])
def test_fault_8_damaged_sections_are_refused_at_load(tiny_map, tmp_path, damage):
    from nr_reloc.pipeline import Relocalizer

    m = copy_map(tiny_map, tmp_path / "m")
    name = damage(m)
    with pytest.raises(MapError, match=name.replace(".", r"\.")):
        Relocalizer.from_map_dir(m)


def test_fault_8_cli_names_the_damaged_file(tiny_map, tmp_path, capsys):
    m = copy_map(tiny_map, tmp_path / "m")
    _damage_truncated_tree(m)
    assert main(["relocalize", str(m), SPEC, "--frames", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tree.npz" in err[0] and "Traceback" not in err[0]


# ---------------------------------------------------------------------- case 9
@pytest.mark.parametrize("section", [{"network": 5}, {"training": {"epochs": "x"}}, {"training": {"lr": "fast"}},
                                     {"network": {"n_context": "many"}}, {"training": 3}])
def test_fault_9_map_config_is_validated_before_any_work(tmp_path, capsys, section):
    from nr_reloc.config import ConfigError

    with pytest.raises(ConfigError):
        MapBuildConfig.from_dict({**TINY, **section})
    cfg = write_config(tmp_path / "bad.yaml", {**TINY, **section})
    out = tmp_path / "m"
    assert main(["map", SPEC, str(out), "--config", str(cfg), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert str(cfg) in err and "Traceback" not in err
    assert not out.exists()  # refused before the scene stage wrote anything
