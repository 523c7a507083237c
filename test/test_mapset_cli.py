"""The command line on map sets: ``nr-reloc mapset``, ``info SET``, ``relocalize SET``, ``eval SET``.

Editing and listing run on stand-in maps (test_mapset.fake_map); relocalization on
the three small synthetic rooms of multimap_helpers.py, with query frames of room 0 read from its
synthetic spec (the frames its own map solves).
"""

from __future__ import annotations

import json

import pytest

from multimap_helpers import ROOM_SEEDS, good_frames, room_maps  # noqa: F401  (fixtures)
from nr_reloc.cli import main
from nr_reloc.mapdir import FORMAT_VERSION
from nr_reloc.mapset import MAPSET_FILE, MapSet
from test_mapset import fake_map

ROOM0 = "synthetic:seed=0,path=map,n=24,size=160x120"  # room 0's mapping path, as bench/tiny_map.py builds it
FAST = "routing:\n  n_queries: 512\n"  # as test_multimap relocalizes


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


# ------------------------------------------------------------------------------------ editing


def test_mapset_create_add_remove_list(tmp_path, capsys):
    a = fake_map(tmp_path / "kitchen", (200, 30, 30))
    b = fake_map(tmp_path / "office", (30, 200, 30))
    c = fake_map(tmp_path / "hall", (30, 30, 200))
    s = tmp_path / "set"
    assert main(["mapset", "create", str(s), str(a), str(b), "--id", "k", "--id", "o", "--frame", "kitchen_map",
                 "--frame", "office_map"]) == 0
    assert "created map set" in capsys.readouterr().out
    assert [(e.id, e.map_frame) for e in MapSet.load(s).entries()] == [("k", "kitchen_map"), ("o", "office_map")]

    # An existing set is refused without --overwrite, and left as it was.
    assert main(["mapset", "create", str(s), str(c)]) == 1
    err = _err_line(capsys)
    assert "already exists" in err and str(s / MAPSET_FILE) in err
    assert MapSet.load(s).ids() == ["k", "o"]
    assert main(["mapset", "create", str(s), str(a), "--overwrite"]) == 0  # defaults: directory name, map_<id>
    capsys.readouterr()
    assert [(e.id, e.map_frame) for e in MapSet.load(s).entries()] == [("kitchen", "map_kitchen")]
    assert not (s / "descriptors" / "o.npz").exists()  # the replaced set's descriptors went with it

    assert main(["mapset", "add", str(s), str(b), "--id", "office", "--frame", "office_map"]) == 0
    assert main(["mapset", "add", str(s), str(c)]) == 0
    capsys.readouterr()
    assert main(["mapset", "add", str(s), str(c)]) == 1  # the id 'hall' is taken
    err = _err_line(capsys)
    assert "'hall' is already in the set" in err and MAPSET_FILE in err
    assert main(["mapset", "add", str(s), str(tmp_path / "gone"), "--id", "gone"]) == 1
    err = _err_line(capsys)
    assert "map 'gone'" in err and MAPSET_FILE in err
    assert main(["mapset", "remove", str(s), "office"]) == 0
    capsys.readouterr()
    assert main(["mapset", "remove", str(s), "office"]) == 1
    assert "no map has the id 'office'" in _err_line(capsys)

    assert main(["mapset", "list", str(s), "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert [(m["id"], m["map_frame"]) for m in listing["maps"]] == [("kitchen", "map_kitchen"), ("hall", "map_hall")]
    assert listing["maps"][1]["path"] == str(c.resolve()) and all(m["disk_bytes"] > 0 for m in listing["maps"])
    assert all(m["format_version"] == FORMAT_VERSION for m in listing["maps"])
    assert main(["mapset", "list", str(s)]) == 0
    text = capsys.readouterr().out
    assert "2 maps" in text and "map_hall" in text and str(c.resolve()) in text


def test_mapset_refusals(tmp_path, capsys):
    a = fake_map(tmp_path / "a")
    assert main(["mapset", "create", str(tmp_path / "s"), str(a), str(tmp_path / "missing")]) == 1
    err = _err_line(capsys)
    assert "map 'missing'" in err and str(tmp_path / "s" / MAPSET_FILE) in err
    assert not (tmp_path / "s" / MAPSET_FILE).exists()  # nothing written for a refused map
    assert main(["mapset", "create", str(tmp_path / "s"), str(a), "--id", "x", "--id", "y"]) == 2
    assert "once per map" in _err_line(capsys)
    assert main(["mapset", "create", str(tmp_path / "s"), str(a), str(a)]) == 1  # both would be 'a'
    assert "two maps have the id 'a'" in _err_line(capsys)
    assert main(["mapset", "list", str(tmp_path)]) == 1
    assert "is not an nr_reloc map set" in _err_line(capsys)
    with pytest.raises(SystemExit) as e:
        main(["mapset", "add", "--help"])
    assert e.value.code == 0 and "--frame FRAME" in capsys.readouterr().out


# ----------------------------------------------------------------------- sets of real maps


@pytest.fixture(scope="module")
def rooms(room_maps, tmp_path_factory):
    """The set of rooms 0, 1, 2 (ids room0..room2), made through the command line."""
    s = tmp_path_factory.mktemp("cli_set") / "rooms"
    argv = ["mapset", "create", str(s)] + [str(room_maps[i]) for i in ROOM_SEEDS]
    for i in ROOM_SEEDS:
        argv += ["--id", f"room{i}"]
    assert main(argv) == 0
    return s


@pytest.fixture(scope="module")
def good_index(room_maps, good_frames):
    """Positions in room 0's mapping path of two frames its own map solves."""
    return json.loads((room_maps[0] / "node_test_good_frames.json").read_text())[:2]


@pytest.fixture(scope="module")
def fast_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "reloc.yaml"
    p.write_text(FAST)
    return p


def test_info_of_a_set(rooms, room_maps, capsys):
    assert main(["info", str(rooms), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [(m["id"], m["map_frame"]) for m in info["maps"]] == [(f"room{i}", f"map_room{i}") for i in ROOM_SEEDS]
    assert info["maps"][0]["path"] == str(room_maps[0].resolve())
    assert info["maps"][0]["info"]["tree"]["levels"] == 3 and info["maps"][0]["info"]["disk_bytes"] > 0
    assert main(["info", str(rooms)]) == 0
    text = capsys.readouterr().out.splitlines()
    assert text[0].startswith("map set") and "3 maps" in text[0]
    assert "room1  frame map_room1" in text[3] and "tree 3 x 8-way" in text[4] and "modes" in text[4]


def test_relocalize_names_the_map_of_the_frame(rooms, good_index, fast_config, capsys):
    i = good_index[0]
    assert main(["relocalize", str(rooms), ROOM0, "--frames", str(i), "--json", "--config", str(fast_config),
                 "--truth-map", "room0"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["success"] and (d["map_id"], d["map_frame"]) == ("room0", "map_room0") and d["reason"] == "ok"
    assert [c["id"] for c in d["candidates"]][0] == "room0" and len(d["candidates"]) == 3
    assert d["candidates"][0]["tried"] and d["candidates"][0]["evidence"] > 0 and d["disputed_by"] == []
    assert d["translation_error_m"] < 0.03  # the ground truth is in room0's frame

    # Restricted to one map: only that map is searched.
    assert main(["relocalize", str(rooms), ROOM0, "--frames", str(i), "--json", "--config", str(fast_config),
                 "--map-id", "room1"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [(c["id"], c["tried"]) for c in d["candidates"]] == [("room1", True)]
    assert d["map_id"] in (None, "room1") and "translation_error_m" not in d  # no --truth-map: no errors

    # An unknown id fails every frame with the library's reason; the text names it.
    assert main(["relocalize", str(rooms), ROOM0, "--frames", str(i), "--map-id", "attic"]) == 0
    out = capsys.readouterr().out
    assert "FAILED (unknown_map: the map set holds no map 'attic'" in out and "none searched" in out


def test_relocalize_refusals(rooms, room_maps, tmp_path, capsys):
    assert main(["relocalize", str(rooms), ROOM0, "--method", "baseline"]) == 2
    assert "--method baseline takes a single map" in _err_line(capsys)
    assert main(["relocalize", str(room_maps[0]), ROOM0, "--map-id", "room0"]) == 2
    assert "--map-id only applies to a map set" in _err_line(capsys)
    assert main(["relocalize", str(rooms), ROOM0, "--truth-map", "nowhere"]) == 1
    assert "no map has the id 'nowhere'" in _err_line(capsys)
    # A set naming a map that is gone: one line naming the set's file.
    bad = tmp_path / "bad"
    bad.mkdir()
    data = json.loads((rooms / MAPSET_FILE).read_text())
    data["maps"][1]["path"] = str(tmp_path / "gone")
    (bad / MAPSET_FILE).write_text(json.dumps(data))
    assert main(["relocalize", str(bad), ROOM0]) == 1
    err = _err_line(capsys)
    assert str(bad / MAPSET_FILE) in err and "map 'room1'" in err
    cfg = tmp_path / "c.yaml"
    cfg.write_text("multimap:\n  top_kk: 2\n")
    assert main(["relocalize", str(rooms), ROOM0, "--config", str(cfg)]) == 1
    assert "top_kk" in _err_line(capsys)


def test_eval_on_a_set_scores_the_map_of_each_answer(rooms, room_maps, good_index, fast_config, tmp_path, capsys):
    frames = ",".join(str(i) for i in good_index)
    common = [ROOM0, "--frames", frames, "--config", str(fast_config), "--no-progress"]
    assert main(["eval", str(room_maps[0]), *common, "--out", str(tmp_path / "single")]) == 0
    single = json.loads((tmp_path / "single" / "summary.json").read_text())
    assert main(["eval", str(rooms), *common, "--truth-map", "room0", "--out", str(tmp_path / "set")]) == 0
    out = capsys.readouterr().out
    assert "in the truth map (room0): 2, in another map: 0" in out
    summary = json.loads((tmp_path / "set" / "summary.json").read_text())
    maps = json.loads((tmp_path / "set" / "maps.json").read_text())
    assert maps["frames"] == 2 and maps["right_map"] == maps["accepted"] == 2 and maps["wrong_map_accepted"] == 0
    assert maps["right_map_fraction"] == 1.0 and maps["retrieval_top1"] == 1.0
    # Answered in the right room, a frame scores as its own map scores it.
    assert summary["pose_5cm5deg"] == single["pose_5cm5deg"] == 1.0
    rows = (tmp_path / "set" / "maps.csv").read_text().splitlines()
    assert rows[0].startswith("frame_id,truth_map,map_id,map_frame,right_map") and ",room0,room0,map_room0,1," in rows[1]

    # Told the ground truth is in another room, the same answers are poses in the wrong map:
    # accepted, wrong beyond every threshold.
    assert main(["eval", str(rooms), *common, "--truth-map", "room1", "--out", str(tmp_path / "wrong")]) == 0
    summary = json.loads((tmp_path / "wrong" / "summary.json").read_text())
    maps = json.loads((tmp_path / "wrong" / "maps.json").read_text())
    assert maps["wrong_map_accepted"] == 2 and maps["right_map_fraction"] == 0.0 and maps["retrieval_top1"] == 0.0
    assert summary["pose_5cm5deg"] == 0.0 and summary["accepted_wrong"] == 1.0 and summary["outlier_05"] == 1.0

    # Restricted to one map, only it is searched.
    assert main(["eval", str(rooms), *common, "--truth-map", "room0", "--map-id", "room1", "--out",
                 str(tmp_path / "restricted")]) == 0
    rows = (tmp_path / "restricted" / "maps.csv").read_text().splitlines()[1:]
    assert all(r.split(",")[7] == "room1" for r in rows)  # tried: room1 alone


def test_eval_on_a_set_refusals(rooms, room_maps, tmp_path, capsys):
    out = ["--out", str(tmp_path / "r"), "--no-progress"]
    assert main(["eval", str(rooms), ROOM0, "--frames", "0", *out]) == 2
    err = _err_line(capsys)
    assert "--truth-map" in err and "3 maps" in err
    assert main(["eval", str(rooms), ROOM0, "--frames", "0", "--truth-map", "room0", "--record", str(tmp_path / "b"), *out]) == 2
    assert "--record" in _err_line(capsys)
    assert main(["eval", str(rooms), ROOM0, "--frames", "0", "--truth-map", "attic", *out]) == 1
    assert "no map has the id 'attic'" in _err_line(capsys)
    assert main(["eval", str(room_maps[0]), ROOM0, "--frames", "0", "--truth-map", "room0", *out]) == 2
    assert "--truth-map only applies to a map set" in _err_line(capsys)
    assert not (tmp_path / "r").exists()
