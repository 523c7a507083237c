"""The multi-map relocalizer on three small synthetic rooms (seeds 0, 1, 2) and one outside the set (seed 3).

The rooms and the frames relocalized end to end (the tiny map's mapping frames its own single-map
Relocalizer solves) are the fixtures of multimap_helpers.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from multimap_helpers import ROOM_SEEDS, UNMAPPED_SEED, good_frames, room_maps  # noqa: F401  (fixtures)


@pytest.fixture(scope="module")
def map_set(room_maps, tmp_path_factory):
    from nr_reloc.mapset import MapSet

    return MapSet.create(tmp_path_factory.mktemp("set") / "rooms", [room_maps[s] for s in ROOM_SEEDS],
                         ids=[f"room{s}" for s in ROOM_SEEDS])


def _relocalizer(map_set, **kw):
    from nr_reloc.multimap import MultiMapConfig, MultiMapRelocalizer
    from nr_reloc.pipeline import RelocalizerConfig

    return MultiMapRelocalizer(map_set, MultiMapConfig(**kw), RelocalizerConfig.from_dict({"routing": {"n_queries": 512}}))


def test_retrieval_ranks_each_room_first(map_set):
    from bench.tiny_map import HEIGHT, WIDTH

    from nr_reloc.datasets.synthetic import make_synthetic_scene

    mm = _relocalizer(map_set)
    for seed in ROOM_SEEDS:
        maps, queries, _ = make_synthetic_scene(seed=seed, n_map=8, n_query=4, width=WIDTH, height=HEIGHT)
        for f in [maps[0], maps[5], queries[1], queries[3]]:  # queries: the changed room
            ranked = mm.rank(f)
            assert ranked[0][0] == f"room{seed}", (f.frame_id, ranked)
    assert mm.loaded_maps() == []  # ranking loads nothing


def test_frames_relocalize_in_their_own_map(map_set, good_frames):
    from nr_reloc.geometry import rotation_error_deg, translation_error_m

    mm = _relocalizer(map_set)
    for f in good_frames:
        r = mm.relocalize(f)
        assert r.success and r.reason == "ok" and not r.uncertain, r.candidates
        assert (r.map_id, r.map_frame) == ("room0", "map_room0")
        assert translation_error_m(r.result.T_world_cam, f.T_world_cam) < 0.03
        assert rotation_error_deg(r.result.T_world_cam, f.T_world_cam) < 2.0
        # A clear retrieval winner with a confident pose: no second map is tried.
        assert r.tried == ["room0"], r.candidates
        assert [c.map_id for c in r.candidates][0] == "room0" and len(r.candidates) == 3
        assert set(r.timings_ms) >= {"retrieval", "load", "relocalize", "evidence", "total"}
        assert r.timings_ms["retrieval"] < r.timings_ms["relocalize"]
        # The evidence takes the refiner's own colour agreement at the pose, which is what a fresh
        # measurement at that pose gives.
        refiner = mm._loaded["room0"].relocalizer.refiner
        fresh = refiner.colour_agreement(refiner.colour_samples(f.depth, f.color, f.intrinsics), r.result.T_world_cam)
        assert np.isfinite(r.result.colour_agreement) and r.result.colour_agreement == pytest.approx(fresh, abs=1e-9)
        c = r.candidates[0]
        assert c.colour_agreement == r.result.colour_agreement
        assert c.evidence == pytest.approx(r.result.fitness * min(max(fresh, 0.0), 1.0))
    assert [m["map_id"] for m in mm.loaded_maps()] == ["room0"] and mm.load_seconds > 0


def test_a_restricted_request_searches_only_its_map(map_set, good_frames):
    mm = _relocalizer(map_set)
    r = mm.relocalize(good_frames[0], map_id="room1")
    assert [c.map_id for c in r.candidates] == ["room1"] and r.tried == ["room1"]
    assert [m["map_id"] for m in mm.loaded_maps()] == ["room1"]
    if not r.success:  # a restricted failure keeps the map's own reason
        assert r.reason == r.candidates[0].reason != "no_map"
    else:
        assert r.map_id == "room1"
    ok = mm.relocalize(good_frames[0], map_id="room0")
    assert ok.success and ok.map_id == "room0" and ok.tried == ["room0"]
    bad = mm.relocalize(good_frames[0], map_id="attic")
    assert not bad.success and bad.reason.startswith("unknown_map") and "'attic'" in bad.reason
    assert bad.candidates == [] and "room0, room1, room2" in bad.reason


def test_maps_load_lazily_and_the_least_recently_used_is_evicted(map_set):
    mm = _relocalizer(map_set, max_loaded_maps=2)
    assert mm.loaded_maps() == [] and mm.load_seconds == 0
    for i in ("room0", "room1", "room0", "room2"):
        mm.get(i)
    assert [m["map_id"] for m in mm.loaded_maps()] == ["room0", "room2"]  # room1 was the least recently used
    assert [i for i, _ in mm.load_log] == ["room0", "room1", "room2"]  # room0's second use was no load
    assert all(m["load_seconds"] > 0 and m["mb"] > 0 and m["map_frame"] == f"map_{m['map_id']}" for m in mm.loaded_maps())
    mm.get("room1")
    assert [m["map_id"] for m in mm.loaded_maps()] == ["room2", "room1"]

    tight = _relocalizer(map_set, max_loaded_maps=3, max_loaded_mb=0.001)  # every map is over budget: one at a time
    for i in ("room0", "room1"):
        tight.get(i)
    assert [m["map_id"] for m in tight.loaded_maps()] == ["room1"]


def test_the_mmap_threshold_is_pinned_only_where_maps_can_be_evicted(map_set, monkeypatch):
    import nr_reloc.multimap as multimap

    pinned = []
    monkeypatch.setattr(multimap, "pin_mmap_threshold", lambda kb: pinned.append(kb) or True)
    _relocalizer(map_set, max_loaded_maps=3)  # the whole set fits: malloc is left alone
    _relocalizer(map_set, max_loaded_maps=2, mmap_threshold_kb=None)
    assert pinned == []
    _relocalizer(map_set, max_loaded_maps=2)
    assert pinned == [1024]


def test_a_room_outside_the_set_fails_with_no_map(map_set):
    from bench.tiny_map import HEIGHT, WIDTH

    from nr_reloc.datasets.synthetic import make_synthetic_scene

    mm = _relocalizer(map_set)
    seq, _, _ = make_synthetic_scene(seed=UNMAPPED_SEED, n_map=8, width=WIDTH, height=HEIGHT)
    for f in (seq[0], seq[4]):
        r = mm.relocalize(f)
        assert not r.success and r.reason == "no_map" and r.map_id is None and r.map_frame is None
        tried = [c for c in r.candidates if c.tried]
        assert 1 <= len(tried) <= 2  # top_k, less the maps whose colours rule the room out
        assert all(not c.success and c.reason not in ("ok", "not tried") for c in tried)


def test_two_maps_accepting_a_frame_are_decided_by_evidence_or_answered_uncertain(room_maps, good_frames, tmp_path, monkeypatch):
    from nr_reloc.mapset import MapSet
    from nr_reloc.multimap import MultiMapRelocalizer

    # The same map under two ids: both accept every frame either accepts, with equal evidence.
    s = MapSet.create(tmp_path / "twins", [room_maps[0], room_maps[0], room_maps[1]], ids=["room0", "twin", "room1"])
    single = _relocalizer(s).relocalize(good_frames[0], map_id="room0")
    mm = _relocalizer(s)
    r = mm.relocalize(good_frames[0])
    assert r.success and r.uncertain and r.tried == ["room0", "twin"] and r.disputed_by == ["twin"]
    assert r.map_id == "room0"
    np.testing.assert_allclose(r.result.T_world_cam, single.result.T_world_cam)
    term = r.result.covariance_terms["maps"]
    np.testing.assert_allclose(r.result.covariance - single.result.covariance, term)
    assert term[0, 0] == pytest.approx(1.0) and r.result.position_sigma_m >= 1.0 > single.result.position_sigma_m

    # Where one map's evidence is clearly higher, it wins and the answer is certain.
    real = MultiMapRelocalizer._evidence

    def biased(self, m, frame, res):
        e, ncc, chroma = real(self, m, frame, res)
        return (e if m.map_id == "twin" else e * 0.5), ncc, chroma

    monkeypatch.setattr(MultiMapRelocalizer, "_evidence", biased)
    r = mm.relocalize(good_frames[0])
    assert r.success and not r.uncertain and r.map_id == "twin" and r.disputed_by == []
    np.testing.assert_allclose(r.result.covariance, single.result.covariance)


def test_a_pose_with_too_little_evidence_is_not_taken_for_its_room(map_set, good_frames):
    # The frame's own map accepts it with some evidence e; with min_evidence above e the same answer
    # counts as a rejection, and with no other map accepting it the frame is no_map.
    plain = _relocalizer(map_set).relocalize(good_frames[0])
    assert plain.success and plain.map_id == "room0"
    e = max(c.evidence for c in plain.candidates if c.success)
    assert 0.0 < e < 1.0
    # (clear_lead off: its lead would exempt it)
    strict = _relocalizer(map_set, min_evidence=min(1.0, e + 1e-3), clear_lead=None)
    r = strict.relocalize(good_frames[0])
    assert not r.success and r.reason == "no_map" and r.map_id is None
    own = next(c for c in r.candidates if c.map_id == "room0")
    assert own.tried and not own.success and own.reason.startswith("low_evidence")
    # A request restricted to the map fails with that reason instead of no_map.
    only = strict.relocalize(good_frames[0], map_id="room0")
    assert not only.success and only.reason.startswith("low_evidence") and only.map_id is None
    # Just below the evidence the answer stands.
    ok = _relocalizer(map_set, min_evidence=max(0.0, e - 1e-3), clear_lead=None).relocalize(good_frames[0])
    assert ok.success and ok.map_id == "room0"
    # A clear retrieval lead exempts the pose from min_evidence: at the frame's own lead the answer
    # stands, just above it the evidence decides again. The lead is over every map of the set, also
    # for a restricted request.
    lead = next(c.lead for c in plain.candidates if c.map_id == "room0")
    others = max(c.score for c in plain.candidates if c.map_id != "room0")
    assert lead == pytest.approx(plain.candidates[0].score - others) and lead > 0
    for restrict in (None, "room0"):
        led = _relocalizer(map_set, min_evidence=min(1.0, e + 1e-3), clear_lead=lead - 1e-6).relocalize(
            good_frames[0], map_id=restrict)
        assert led.success and led.map_id == "room0", led.candidates
        assert led.candidates[0].lead == pytest.approx(lead)
        not_led = _relocalizer(map_set, min_evidence=min(1.0, e + 1e-3), clear_lead=lead + 1e-3).relocalize(
            good_frames[0], map_id=restrict)
        assert not not_led.success and not_led.candidates[0].reason.startswith("low_evidence")


def test_a_pose_that_fits_the_room_in_other_hues_is_not_taken_for_its_room(map_set, good_frames):
    # Rotating the colour channels leaves every grey level, so the frame's depth, its grey-level
    # patterns and the evidence (fitness x grey-level correlation) of its pose in its own map as they
    # were: a room of the same shape and patterns in other colours. Only the chroma agreement tells.
    import dataclasses

    f = good_frames[0]
    plain = _relocalizer(map_set).relocalize(f, map_id="room0")
    assert plain.success and plain.candidates[0].chroma_agreement > 0.5
    hues = dataclasses.replace(f, color=np.ascontiguousarray(np.asarray(f.color)[..., [2, 0, 1]]))
    # (the routing networks see colours too: the prior gives refinement the pose to start from)
    prior = plain.result.T_world_cam
    r = _relocalizer(map_set).relocalize(hues, map_id="room0", prior_T_world_cam=prior)
    c = r.candidates[0]
    assert not r.success and c.tried and c.reason.startswith("low_evidence: chroma agreement")
    assert c.chroma_agreement < 0.2 and c.evidence == pytest.approx(plain.candidates[0].evidence, abs=0.02)
    assert _relocalizer(map_set).relocalize(hues, prior_T_world_cam=prior, prior_map_id="room0").reason == "no_map"
    # Without the chroma rule the pose is answered in that room.
    loose = _relocalizer(map_set, min_chroma_agreement=0.0).relocalize(hues, map_id="room0", prior_T_world_cam=prior)
    assert loose.success and loose.map_id == "room0"
    # A white balance that drifted since mapping (a gain per channel) is compensated.
    gains = np.array([1.15, 1.0, 0.85])
    warm = dataclasses.replace(f, color=np.clip(np.asarray(f.color) * gains, 0, 255).astype(np.uint8))
    w = _relocalizer(map_set).relocalize(warm, map_id="room0")
    assert w.success and w.candidates[0].chroma_agreement > 0.5
