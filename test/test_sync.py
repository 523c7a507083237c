"""ApproximateTimeSynchronizer: the message_filters matching rules, reproduced without ROS."""

import random
import threading
from types import SimpleNamespace

import pytest

from nr_reloc.node.sync import ApproximateTimeSynchronizer, header_stamp_ns, synchronize_offline

MS = 1_000_000


def msg(tag, stamp_ns):
    """A message-like object with a ROS-style header stamp."""
    return SimpleNamespace(tag=tag, header=SimpleNamespace(stamp=SimpleNamespace(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)))


def tags(matched):
    return tuple(m.tag for m in matched)


def test_header_stamp_ns_reads_sec_and_nanosec():
    assert header_stamp_ns(msg("a", 12 * 10**9 + 345)) == 12 * 10**9 + 345


def test_identical_stamps_pair_in_input_order():
    out = []
    sync = ApproximateTimeSynchronizer(2, 10, 0.01, callback=lambda a, b: out.append((a.tag, b.tag)))
    assert sync.add(msg("c0", 0), 0) is None
    assert tags(sync.add(msg("d0", 0), 1)) == ("c0", "d0")
    # Order of arrival does not matter: depth first, colour second still gives (colour, depth).
    assert sync.add(msg("d1", 33 * MS), 1) is None
    assert tags(sync.add(msg("c1", 33 * MS), 0)) == ("c1", "d1")
    assert out == [("c0", "d0"), ("c1", "d1")]
    assert sync.queued() == [[], []]


def test_within_slop_matches_beyond_does_not():
    sync = ApproximateTimeSynchronizer(2, 10, 0.010)
    sync.add(msg("c", 100 * MS), 0)
    assert sync.add(msg("far", 111 * MS), 1) is None  # 11 ms > 10 ms slop
    assert tags(sync.add(msg("near", 109 * MS), 1)) == ("c", "near")
    # The unmatched far message stays queued.
    assert sync.queued() == [[], [111 * MS]]


def test_spread_equal_to_slop_is_not_emitted_and_zero_slop_never_emits():
    # message_filters keeps candidates with |dt| <= slop but emits only when max - min < slop.
    sync = ApproximateTimeSynchronizer(2, 10, 0.010)
    sync.add(msg("c", 0), 0)
    assert sync.add(msg("d", 10 * MS), 1) is None
    zero = ApproximateTimeSynchronizer(2, 10, 0.0)
    zero.add(msg("c", 5), 0)
    assert zero.add(msg("d", 5), 1) is None


def test_pivot_takes_the_closest_candidate_and_leaves_the_others():
    sync = ApproximateTimeSynchronizer(2, 10, 0.015)
    for t in (0, 10, 20):
        sync.add(msg(f"c{t}", t * MS), 0)
    matched = sync.add(msg("d12", 12 * MS), 1)
    assert tags(matched) == ("c10", "d12")
    assert sync.queued() == [[0, 20 * MS], []]


def test_equal_distance_keeps_arrival_order():
    sync = ApproximateTimeSynchronizer(2, 10, 0.015)
    sync.add(msg("late", 20 * MS), 0)
    sync.add(msg("early", 0), 0)
    # Both are 10 ms from the pivot: the one that arrived first wins.
    assert tags(sync.add(msg("d", 10 * MS), 1)) == ("late", "d")


def test_combinations_tried_in_product_order_until_spread_fits():
    sync = ApproximateTimeSynchronizer(3, 10, 0.012)
    sync.add(msg("a95", 95 * MS), 0)
    sync.add(msg("a108", 108 * MS), 0)
    sync.add(msg("b110", 110 * MS), 1)
    # Pivot 100 on input 2: (95, 110, 100) spans 15 ms >= 12; the next, (108, 110, 100), spans 10 ms.
    assert tags(sync.add(msg("p100", 100 * MS), 2)) == ("a108", "b110", "p100")
    assert sync.queued() == [[95 * MS], [], []]


def test_first_fitting_combination_wins_even_if_a_tighter_one_exists():
    # Product order is by distance to the pivot on the first queue, not by total spread.
    sync = ApproximateTimeSynchronizer(3, 10, 0.020)
    sync.add(msg("a98", 98 * MS), 0)   # closest to the pivot on input 0
    sync.add(msg("a106", 106 * MS), 0)
    sync.add(msg("b110", 110 * MS), 1)
    # (98, 110, 100) spans 12 ms < 20: emitted although (106, 110, 100) would span only 10 ms.
    assert tags(sync.add(msg("p100", 100 * MS), 2)) == ("a98", "b110", "p100")


def test_missing_candidate_on_any_input_emits_nothing():
    sync = ApproximateTimeSynchronizer(3, 10, 0.010)
    sync.add(msg("a", 0), 0)
    assert sync.add(msg("b", 1 * MS), 1) is None  # input 2 is still empty
    assert tags(sync.add(msg("c", 2 * MS), 2)) == ("a", "b", "c")


def test_queue_evicts_oldest_stamp_first():
    sync = ApproximateTimeSynchronizer(2, 2, 0.005)
    # Stamps arrive out of order; eviction removes the smallest stamp, not the first arrival.
    sync.add(msg("c30", 30 * MS), 0)
    sync.add(msg("c10", 10 * MS), 0)
    sync.add(msg("c20", 20 * MS), 0)
    assert sorted(sync.queued()[0]) == [20 * MS, 30 * MS]
    assert sync.evicted == 1
    assert sync.add(msg("d10", 10 * MS), 1) is None  # its partner was evicted
    assert tags(sync.add(msg("d20", 20 * MS), 1)) == ("c20", "d20")


def test_duplicate_stamp_replaces_the_queued_message():
    sync = ApproximateTimeSynchronizer(2, 5, 0.005)
    sync.add(msg("first", 7 * MS), 0)
    sync.add(msg("second", 7 * MS), 0)
    assert sync.queued()[0] == [7 * MS]
    assert tags(sync.add(msg("d", 7 * MS), 1)) == ("second", "d")


def test_explicit_stamp_overrides_header_and_headerless_messages_need_one():
    sync = ApproximateTimeSynchronizer(2, 5, 0.005)
    sync.add("plain-a", 0, stamp_ns=1000)
    assert sync.add("plain-b", 1, stamp_ns=1500) == ("plain-a", "plain-b")
    with pytest.raises(AttributeError):
        sync.add("headerless", 0)


def test_multiple_callbacks_each_receive_every_set():
    a, b = [], []
    sync = ApproximateTimeSynchronizer(2, 5, 0.005, callback=lambda *m: a.append(tags(m)))
    sync.register_callback(lambda *m: b.append(tags(m)))
    sync.add(msg("x", 0), 0)
    sync.add(msg("y", 0), 1)
    assert a == b == [("x", "y")]


@pytest.mark.parametrize(
    "kwargs",
    [dict(n_inputs=0, queue_size=5, slop=0.1), dict(n_inputs=2, queue_size=0, slop=0.1),
     dict(n_inputs=2, queue_size=5, slop=-0.1), dict(n_inputs=2, queue_size=5, slop=float("nan"))],
)
def test_invalid_construction_is_rejected(kwargs):
    with pytest.raises(ValueError):
        ApproximateTimeSynchronizer(**kwargs)


def test_out_of_range_input_index_is_rejected():
    sync = ApproximateTimeSynchronizer(2, 5, 0.1)
    with pytest.raises(IndexError):
        sync.add(msg("x", 0), 2)


def test_rgbd_stream_with_offset_and_late_depth_pairs_every_frame():
    # Colour at 30 Hz, depth stamped 3 ms later and delivered two frames late, camera_info
    # with the colour stamp: every frame must come out exactly once, in order.
    period = 33_333_333
    n = 40
    sync = ApproximateTimeSynchronizer(3, 5, 0.010)
    out = []
    sync.register_callback(lambda c, d, i: out.append((c.tag, d.tag, i.tag)))
    for k in range(n + 2):
        if k < n:
            sync.add(msg(f"c{k}", k * period), 0)
            sync.add(msg(f"i{k}", k * period), 2)
        if k >= 2:
            j = k - 2
            sync.add(msg(f"d{j}", j * period + 3 * MS), 1)
    assert out == [(f"c{k}", f"d{k}", f"i{k}") for k in range(n)]


def test_colour_faster_than_depth_pairs_each_depth_with_its_nearest_colour():
    period = 33_333_333
    colour = [(k * period, f"c{k}") for k in range(30)]
    depth = [(k * period + 1 * MS, f"d{k}") for k in range(0, 30, 2)]  # 15 Hz
    sets = synchronize_offline([[(s, msg(t, s)) for s, t in colour], [(s, msg(t, s)) for s, t in depth]], 10, 0.010)
    assert [tags(m) for m in sets] == [(f"c{k}", f"d{k}") for k in range(0, 30, 2)]


def test_random_jittered_streams_respect_the_invariants():
    rng = random.Random(7)
    slop, queue_size = 0.008, 4
    period = 33 * MS
    streams = []
    for i in range(3):
        s = []
        for k in range(200):
            if rng.random() < 0.1:  # dropped message
                continue
            s.append((k * period + rng.randint(-5 * MS, 5 * MS) + i, msg(f"{i}:{k}", 0)))
        streams.append(s)
    sync = ApproximateTimeSynchronizer(3, queue_size, slop)
    stamp_of = {}
    events = sorted(((st, i, m) for i, s in enumerate(streams) for st, m in s), key=lambda e: (e[0], e[1]))
    sets = []
    for st, i, m in events:
        stamp_of[id(m)] = st
        got = sync.add(m, i, stamp_ns=st)
        assert all(len(q) <= queue_size for q in sync.queued())
        if got is not None:
            sets.append(got)
    seen = set()
    for s in sets:
        stamps = [stamp_of[id(m)] for m in s]
        assert max(stamps) - min(stamps) < slop * 1e9
        for pos, m in enumerate(s):
            assert m.tag.startswith(f"{pos}:")  # one message from each input, in input order
            assert id(m) not in seen
            seen.add(id(m))
    # Messages of different periods are 23 ms or more apart, beyond the 8 ms slop: a set can only be
    # one period's three messages, and every period whose three arrived within the slop can be paired
    # (about 0.9**3 * 0.9 of the 200). The synchronizer must find nearly all of them.
    by_k = {}
    for i, stream in enumerate(streams):
        for st, m in stream:
            by_k.setdefault(int(m.tag.split(":")[1]), {})[i] = st
    pairable = {k for k, d in by_k.items() if len(d) == 3 and max(d.values()) - min(d.values()) < slop * 1e9}
    found = [int(s[0].tag.split(":")[1]) for s in sets]
    assert all(int(m.tag.split(":")[1]) == k for s, k in zip(sets, found) for m in s)
    assert set(found) <= pairable and 115 < len(pairable) < 150
    print(f"{len(sets)} sets of {len(pairable)} pairable periods")
    assert len(sets) >= 0.95 * len(pairable), (len(sets), len(pairable))


def test_concurrent_adds_emit_each_set_once():
    n = 300
    sync = ApproximateTimeSynchronizer(2, n, 0.005)  # large enough that no thread can outrun eviction
    out = []
    lock = threading.Lock()

    def collect(a, b):
        with lock:
            out.append((a.tag, b.tag))

    sync.register_callback(collect)

    def feed(index, prefix):
        for k in range(n):
            sync.add(msg(f"{prefix}{k}", k * 40 * MS), index)

    threads = [threading.Thread(target=feed, args=(0, "c")), threading.Thread(target=feed, args=(1, "d"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert sorted(out, key=lambda p: int(p[0][1:])) == [(f"c{k}", f"d{k}") for k in range(n)]
