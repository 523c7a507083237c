"""Map sets: created, edited, loaded; bad sets refused with one line naming the file; atomic writes.

The maps here are stand-ins (a manifest with the sections the relocalizer needs and a scene point
archive): a set reads only those, so no map has to be built.
"""

import json
import os
import threading

import numpy as np
import pytest

from nr_reloc.mapdir import MapDirectory
from nr_reloc.mapset import MAPSET_FILE, MapSet, MapSetError, is_map_set
from nr_reloc.retrieval import N_BINS, MapDescriptor, colour_bins, frame_histogram, scores


def fake_map(path, colour=(200, 30, 30), n=500, seed=0):
    """A directory that reads as a complete map: sections scene/tree/routing/leaves, scene points of one colour."""
    md = MapDirectory(path, create=True)
    rng = np.random.default_rng(seed)
    d = md.section_dir("scene", create=True)
    cols = np.clip(np.asarray(colour) + rng.integers(-8, 8, (n, 3)), 0, 255).astype(np.uint8)
    np.savez(d / "points.npz", points=rng.normal(size=(n, 3)).astype(np.float32),
             normals=np.tile([0, 0, 1], (n, 1)).astype(np.float32), colors=cols)
    md.set_section("scene", {"format_version": 1, "files": {"points": "points.npz", "mesh": "mesh.ply"}, "n_points": n})
    for s in ("tree", "routing", "leaves"):
        md.set_section(s, {})
    return path


def one_line(e) -> str:
    s = str(e.value)
    assert "\n" not in s, s
    return s


def test_a_set_is_created_edited_and_loaded(tmp_path):
    a = fake_map(tmp_path / "set" / "kitchen", (200, 30, 30))
    b = fake_map(tmp_path / "elsewhere" / "office-2", (30, 200, 30))
    c = fake_map(tmp_path / "hall", (30, 30, 200))
    s = MapSet.create(tmp_path / "set", [a, b])
    assert is_map_set(tmp_path / "set") and not is_map_set(a)
    assert s.ids() == ["kitchen", "office_2"]  # a directory name made a valid id
    raw = json.loads((tmp_path / "set" / MAPSET_FILE).read_text())
    paths = {m["id"]: m["path"] for m in raw["maps"]}
    assert paths["kitchen"] == "kitchen"  # inside the set: relative
    assert paths["office_2"] == str(b.resolve())  # outside: absolute
    assert {m["map_frame"] for m in raw["maps"]} == {"map_kitchen", "map_office_2"}

    s.add(c, map_id="hall", map_frame="hall_map")
    with pytest.raises(MapSetError) as e:
        s.add(c, map_id="hall")
    assert "already in the set" in one_line(e) and MAPSET_FILE in str(e.value)
    s.remove("office_2")
    assert not (tmp_path / "set" / "descriptors" / "office_2.npz").exists()
    with pytest.raises(MapSetError) as e:
        s.remove("office_2")
    assert "no map has the id 'office_2'" in one_line(e)

    loaded = MapSet.load(tmp_path / "set")
    assert [(e.id, e.map_frame) for e in loaded.entries()] == [("kitchen", "map_kitchen"), ("hall", "hall_map")]
    assert loaded.entry("kitchen").path == a.resolve()
    # The descriptors rank each map's own colour first.
    log_p = np.stack([e.descriptor.log_p for e in loaded.entries()])
    red = np.zeros(N_BINS)
    red[colour_bins(np.array([[200, 30, 30]], np.uint8))] = 1.0
    assert np.argmax(scores(log_p, red)) == 0

    # A set moved as a whole still finds the maps inside it (relative paths); the one outside by its absolute path.
    os.rename(tmp_path / "set", tmp_path / "moved")
    assert MapSet.load(tmp_path / "moved").entry("kitchen").path == (tmp_path / "moved" / "kitchen").resolve()


def test_create_with_ids_and_refused_ids(tmp_path):
    a, b = fake_map(tmp_path / "a"), fake_map(tmp_path / "b", (10, 10, 10))
    s = MapSet.create(tmp_path / "s1", [a, b], ids=["room_1", "room_2"])
    assert s.ids() == ["room_1", "room_2"]
    with pytest.raises(MapSetError) as e:
        MapSet.create(tmp_path / "s1", [a])
    assert "already exists" in one_line(e)
    with pytest.raises(MapSetError) as e:
        MapSet.create(tmp_path / "s2", [a, b], ids=["x", "x"])
    assert "two maps have the id 'x'" in one_line(e) and "s2" in str(e.value)
    with pytest.raises(MapSetError) as e:
        MapSet.create(tmp_path / "s3", [a], ids=["bad id!"])
    assert "'bad id!' is not valid" in one_line(e)
    with pytest.raises(MapSetError) as e:
        s.add(a, map_id="room_3", map_frame="/leading_slash")
    assert "not a valid frame name" in one_line(e)
    assert MapSet.load(tmp_path / "s1").ids() == ["room_1", "room_2"]  # a refused edit wrote nothing


def _write_set(path, maps, version=1):
    path.mkdir(parents=True, exist_ok=True)
    (path / MAPSET_FILE).write_text(json.dumps({"format_version": version, "maps": maps}))
    return path / MAPSET_FILE


@pytest.mark.parametrize("case", ["missing_map", "other_map_version", "duplicate_id", "bad_id", "incomplete_map",
                                  "other_set_version", "not_json"])
def test_bad_sets_are_refused_at_load_with_one_line_naming_the_file(tmp_path, case):
    a = fake_map(tmp_path / "a")
    maps = [{"id": "a", "path": str(a)}]
    want = [MAPSET_FILE]
    if case == "missing_map":
        maps.append({"id": "b", "path": str(tmp_path / "gone")})
        want += ["map 'b'", "does not exist"]
    elif case == "other_map_version":
        b = fake_map(tmp_path / "b")
        m = json.loads((b / "manifest.json").read_text())
        m["format_version"] = 99
        (b / "manifest.json").write_text(json.dumps(m))
        maps.append({"id": "b", "path": str(b)})
        want += ["map 'b'", "manifest.json", "format_version 99"]
    elif case == "duplicate_id":
        maps.append({"id": "a", "path": str(fake_map(tmp_path / "b"))})
        want += ["two maps have the id 'a'"]
    elif case == "bad_id":
        maps.append({"id": "b/c", "path": str(fake_map(tmp_path / "b"))})
        want += ["'b/c' is not valid"]
    elif case == "incomplete_map":
        b = MapDirectory(tmp_path / "b", create=True)
        b.set_section("scene", {})
        maps.append({"id": "b", "path": str(b.path)})
        want += ["map 'b'", "no tree, routing, leaves sections"]
    f = _write_set(tmp_path / "set", maps, version=2 if case == "other_set_version" else 1)
    if case == "other_set_version":
        want += ["format_version 2"]
    if case == "not_json":
        f.write_text("{not json")
        want += ["not valid JSON"]
    with pytest.raises(MapSetError) as e:
        MapSet.load(tmp_path / "set")
    line = one_line(e)
    assert str(f) in line and all(w in line for w in want), line


def test_a_set_without_stored_descriptors_computes_them_in_memory(tmp_path, caplog):
    a = fake_map(tmp_path / "a", (200, 30, 30))
    _write_set(tmp_path / "set", [{"id": "a", "path": str(a)}])
    s = MapSet.load(tmp_path / "set")
    assert s.entry("a").descriptor is not None and "computed it again" in caplog.text
    assert not (tmp_path / "set" / "descriptors").exists()  # loading never writes
    s.refresh()
    caplog.clear()
    MapSet.load(tmp_path / "set")
    assert "computed it again" not in caplog.text


def test_readers_never_see_a_half_written_set(tmp_path):
    maps = [fake_map(tmp_path / f"m{i}", (20 * i, 40, 60)) for i in range(4)]
    s = MapSet.create(tmp_path / "set", maps[:1])
    stop = threading.Event()
    seen, errors = set(), []

    def reader():
        while not stop.is_set():
            try:
                seen.add(len(MapSet.load(tmp_path / "set")))
            except Exception as e:  # any failure to read is what atomic writes rule out
                errors.append(repr(e))

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(5):
            for m in maps[1:]:
                s.add(m)
            for m in maps[1:]:
                s.remove(m.name)
    finally:
        stop.set()
        t.join()
    assert not errors, errors[:3]
    assert seen and seen <= {1, 2, 3, 4}
    assert not [p for p in (tmp_path / "set").rglob("*.tmp")]


def test_frame_histogram_ignores_pixels_without_depth():
    from nr_reloc.camera import Intrinsics
    from nr_reloc.frame import Frame

    color = np.zeros((4, 4, 3), np.uint8)
    color[:2] = (250, 0, 0)
    depth = np.zeros((4, 4), np.float32)
    depth[:2] = 1.0
    h = frame_histogram(Frame(color, depth, Intrinsics(4, 4, 2, 2, 4, 4), None, "f", 0.0), stride=1)
    assert h.sum() == pytest.approx(1.0) and h[colour_bins(np.array([[250, 0, 0]], np.uint8))[0]] == pytest.approx(1.0)
    d = MapDescriptor.from_colors(np.array([[250, 0, 0]] * 10, np.uint8))
    assert np.isfinite(d.log_p).all() and np.argmax(d.log_p) == colour_bins(np.array([[250, 0, 0]], np.uint8))[0]
