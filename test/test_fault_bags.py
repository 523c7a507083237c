"""Damaged bags (fault matrix case 14): bags are written with chunk CRCs that rosbags and mcap both accept, and
a damaged chunk is an error naming the bag and where its messages broke, never frames with wrong
colour and depth."""

import shutil

import numpy as np
import pytest

from fault_helpers import one_line_error, run_cli
from nr_reloc.bags.convert import write_bag
from nr_reloc.bags.reader import BagSequence
from nr_reloc.bags.topics import BagError
from nr_reloc.datasets import open_sequence


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """40 frames of 160x120: about 3.8 MB, four 1 MiB chunks."""
    out = tmp_path_factory.mktemp("fault_bags") / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=40,size=160x120"), out, progress=False)
    return out


def chunks(mcap_file):
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.data_stream import ReadDataStream

    out = []
    with open(mcap_file, "rb") as f:
        for ci in make_reader(f).get_summary().chunk_indexes:
            f.seek(ci.chunk_start_offset + 1 + 8)
            out.append((ci, Chunk.read(ReadDataStream(f))))
    return out


def test_fault_14_bags_carry_chunk_crcs_and_both_readers_accept_them(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    mcap_file = next(bag.glob("*.mcap"))
    cs = chunks(mcap_file)
    assert len(cs) >= 3 and all(c.uncompressed_crc != 0 for _, c in cs)
    with open(mcap_file, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        topics = {}
        for _, channel, _, msg in r.iter_decoded_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
        assert {m.name for m in r.iter_metadata()} == {"rosbag2"}
    assert topics["/camera/color/image_raw"] == 40 and topics["/camera/depth/image_raw"] == 40
    with Reader(bag) as rb:
        assert rb.message_count == sum(topics.values())
        assert {c.topic for c in rb.connections} >= set(topics)
        assert all(c.ext.offered_qos_profiles for c in rb.connections)
    seq = BagSequence(bag)
    want = open_sequence("synthetic:seed=1,path=map,n=40,size=160x120")
    assert (seq[17].color == want[17].color).all()


def damaged_copy(bag, dst, edit):
    shutil.copytree(bag, dst)
    m = next(dst.glob("*.mcap"))
    data = bytearray(m.read_bytes())
    edit(data, chunks(m))
    m.write_bytes(bytes(data))
    return dst


def read_all(path):
    seq = BagSequence(path)
    for i in range(len(seq)):
        seq[i]


def test_fault_14_random_block_in_the_middle_is_detected(bag, tmp_path):
    def garbage(data, cs):
        mid = len(data) // 2
        data[mid:mid + 65536] = np.random.default_rng(0).integers(0, 256, 65536, dtype=np.uint8).tobytes()

    d = damaged_copy(bag, tmp_path / "garbage", garbage)
    with pytest.raises(BagError, match=r"garbage is corrupt .*chunk at byte \d+ \(messages from position \d+"):
        read_all(d)


@pytest.mark.parametrize("seed", range(4))
def test_fault_14_single_byte_flips_in_chunks_are_detected(bag, tmp_path, seed):
    rng = np.random.default_rng(seed)

    def flip(data, cs):
        ci, _ = cs[int(rng.integers(len(cs)))]
        pos = int(rng.integers(ci.chunk_start_offset + 100, ci.chunk_start_offset + ci.chunk_length - 100))
        data[pos] ^= 1 << int(rng.integers(8))

    d = damaged_copy(bag, tmp_path / f"flip{seed}", flip)
    with pytest.raises(BagError, match="is corrupt"):
        read_all(d)


def test_fault_14_commands_refuse_a_damaged_bag(bag, tmp_path):
    def flip(data, cs):
        ci, _ = cs[1]
        data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x10

    d = damaged_copy(bag, tmp_path / "flipped", flip)
    r = run_cli(["replay", d, "--rate", "50"], timeout=120)
    assert r.returncode == 1 and "flipped is corrupt" in one_line_error(r)
    r = run_cli(["eval", tmp_path / "no_map", "--bag", d, "--out", tmp_path / "rep"], timeout=120)
    assert r.returncode == 1 and "flipped is corrupt" in one_line_error(r)
