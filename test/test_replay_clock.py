"""``nr-reloc replay --clock``: the bag time on /clock, as ``ros2 bag play --clock`` publishes it."""

import pytest

from nr_reloc.bags.convert import write_bag
from nr_reloc.bags.topics import COLOR_TOPIC
from nr_reloc.datasets import open_sequence
from test_bags import _bag_raw, _replay_into_probe


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("clock") / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=6,size=96x72"), out, progress=False)
    return out


def test_replay_clock_publishes_the_bag_time(bag, tmp_path):
    color = [t for t, _ in _bag_raw(bag, COLOR_TOPIC)]
    # 6 frames at 30 Hz played at quarter speed: 0.67 s of wall time, /clock at 50 Hz in between. (The
    # probe's /clock subscription can be matched up to a few tenths of a second after its image one,
    # which starts the replay; ticks before it are not received.)
    rec, replay = _replay_into_probe(tmp_path, ["/clock:rosgraph_msgs/msg/Clock", f"{COLOR_TOPIC}:sensor_msgs/msg/Image"],
                                     [str(bag), "--rate", "0.25", "--clock", "50"], ["--idle", "2"])
    out, err = replay.communicate(timeout=30)
    assert replay.returncode == 0, err
    clock = rec["/clock"]["stamps"]
    assert rec[COLOR_TOPIC]["stamps"] == color
    assert clock == sorted(clock), "the bag time never runs backwards within a pass"
    assert clock[0] >= color[0] and clock[-1] == color[-1]
    assert set(color) <= set(clock)  # every message is preceded by its own time
    between = [c for c in clock if c not in set(color)]
    assert len(between) >= 8  # ticks while waiting for the next message (about 33 expected)


def test_replay_without_clock_publishes_none(bag, tmp_path):
    # Played at a tenth of the speed: 1.7 s between the first and the last frame, several times what
    # the probe's /clock subscription needs to be matched (see above), so a replay that published the
    # clock anyway would be seen doing so.
    rec, replay = _replay_into_probe(tmp_path, [f"{COLOR_TOPIC}:sensor_msgs/msg/Image", "/clock:rosgraph_msgs/msg/Clock"],
                                     [str(bag), "--rate", "0.1"], ["--idle", "3"])
    replay.communicate(timeout=30)
    assert replay.returncode == 0
    assert rec[COLOR_TOPIC]["count"] == 6 and rec["/clock"]["count"] == 0


def test_replay_clock_rate_must_be_positive(bag):
    from fault_helpers import run_cli

    r = run_cli(["replay", bag, "--clock", "0"])
    assert r.returncode == 2 and "--clock" in r.stderr
