"""Faults of input data and command-line arguments (fault matrix cases 10-13): a truncated image is an error
naming the file, and arguments that cannot work are usage errors (exit code 2, one line) found
before any work."""

import pytest

from fault_helpers import SPEC, build_tiny_map, one_line_error, run_cli, write_seven_scenes
from nr_reloc.cli import main
from nr_reloc.datasets import open_sequence
from nr_reloc.frame import DatasetError


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return write_seven_scenes(tmp_path_factory.mktemp("fault_data") / "seq", n=6)


# ---------------------------------------------------------------------- case 10
def test_fault_10_truncated_jpeg_is_an_error_naming_the_file(tmp_path):
    from nr_reloc.datasets.imageio import read_color, write_color

    s = open_sequence(SPEC)
    f = tmp_path / "frame.jpg"
    write_color(f, s[0].color)
    good = read_color(f)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(DatasetError, match="frame.jpg is truncated"):
        read_color(f)
    # zero padding after the end-of-image marker (some cameras write it) is fine
    f.write_bytes(data + b"\x00" * 16)
    assert (read_color(f) == good).all()


def test_fault_10_truncated_jpeg_in_a_sequence(tmp_path, capsys):
    from nr_reloc.datasets.imageio import read_color, write_color

    seq = write_seven_scenes(tmp_path / "seq", n=3)
    for i in range(3):  # 7-Scenes colour is JPEG
        p = seq / f"frame-{i:06d}.color.png"
        write_color(seq / f"frame-{i:06d}.color.jpg", read_color(p))
        p.unlink()
    j = seq / "frame-000001.color.jpg"
    j.write_bytes(j.read_bytes()[:-200])
    frames = open_sequence(seq)
    frames[0]
    with pytest.raises(DatasetError, match="frame-000001.color.jpg is truncated"):
        frames[1]


# ---------------------------------------------------------------------- case 11
@pytest.mark.parametrize("suffix", [":5000:6000", ":1:2:0", ":7:"])
def test_fault_11_sequence_ranges_past_the_end_or_zero_steps(seq, suffix):
    from nr_reloc.frame import FrameSelectionError

    with pytest.raises(FrameSelectionError):
        open_sequence(f"{seq}{suffix}")
    r = run_cli(["relocalize", "nowhere_map", f"{seq}{suffix}"])
    assert r.returncode == 2, r.stderr
    assert str(seq) in one_line_error(r)


@pytest.mark.parametrize("args", [
    ["eval", "MAP", "SEQ", "--frames", "1:2:0", "--out", "REPORT"],
    ["eval", "MAP", "SEQ", "--frames", "5000:6000", "--out", "REPORT"],
    ["relocalize", "MAP", "SEQ", "--frames", "3,99"],
    ["convert", "7scenes", "SEQ", "OUT", "--frames", "0:5:0"],
    ["convert", "7scenes", "SEQ", "OUT", "--frames", "99999"],
    ["convert", "7scenes", "SEQ", "OUT", "--frames", "10:20"],
])
def test_fault_11_frame_options_are_usage_errors(seq, tmp_path, args):
    args = [{"SEQ": str(seq), "OUT": str(tmp_path / "bag"), "MAP": str(tmp_path), "REPORT": str(tmp_path / "r")}.get(a, a)
            for a in args]
    r = run_cli(args)
    assert r.returncode == 2, r.stderr
    assert "--frames" in one_line_error(r)
    assert not (tmp_path / "bag").exists() and not list(tmp_path.glob(".bag.*"))


# ---------------------------------------------------------------------- case 12
def test_fault_12_eval_out_is_checked_before_any_work(tmp_path, capsys, monkeypatch):
    import nr_reloc.cli._reloc_common as common

    def no_work(*a, **k):
        raise AssertionError("the map was loaded although --out cannot take the report")

    monkeypatch.setattr(common, "build_method", no_work)
    a_file = tmp_path / "report.txt"
    a_file.write_text("not a folder")
    assert main(["eval", str(tmp_path / "map"), SPEC, "--out", str(a_file), "--no-progress"]) == 1
    assert "not a directory" in capsys.readouterr().err
    full = tmp_path / "old_report"
    full.mkdir()
    (full / "summary.json").write_text("{}")
    assert main(["eval", str(tmp_path / "map"), SPEC, "--out", str(full), "--no-progress"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (full / "summary.json").read_text() == "{}"


def test_fault_12_eval_overwrite_writes_into_an_existing_folder(tmp_path, capsys):
    m = build_tiny_map(tmp_path / "map")
    out = tmp_path / "report"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["eval", str(m), SPEC, "--frames", "0", "--out", str(out), "--overwrite", "--no-progress"]) == 0
    assert (out / "summary.json").exists() and (out / "notes.txt").read_text() == "mine"


# ---------------------------------------------------------------------- case 13
@pytest.mark.parametrize("args,needle", [
    (["replay", "BAG", "--start", "nan"], "--start"),
    (["replay", "BAG", "--start", "-1"], "--start"),
    (["replay", "BAG", "--rate", "inf"], "--rate"),
    (["replay", "BAG", "--remap", "/camera/color/image_raw:=/bad topic"], "not a valid ROS 2 topic name"),
    (["replay", "BAG", "--remap", "/camera/color/image_raw:=/1st/image"], "not a valid ROS 2 topic name"),
    (["replay", "BAG", "--remap", "/camera//x:=/ok"], "not a valid ROS 2 topic name"),
    (["convert", "7scenes", "SEQ", "OUT", "--rate", "0"], "--rate"),
    (["convert", "7scenes", "SEQ", "OUT", "--rate", "inf"], "--rate"),
    (["convert", "7scenes", "SEQ", "OUT", "--rate", "nan"], "--rate"),
    (["convert", "7scenes", "SEQ", "OUT", "--rate", "1e-12"], "--rate"),
])
def test_fault_13_replay_and_convert_options_are_usage_errors(seq, tmp_path, args, needle):
    bag = tmp_path / "in_bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    args = [{"SEQ": str(seq), "OUT": str(tmp_path / "bag"), "BAG": str(bag)}.get(a, a) for a in args]
    r = run_cli(args)
    assert r.returncode == 2, r.stderr
    assert needle in one_line_error(r)
    assert not (tmp_path / "bag").exists() and not list(tmp_path.glob(".bag.*"))


def test_fault_13_a_low_rate_that_fits_still_converts(seq, tmp_path):
    from nr_reloc.bags.reader import BagSequence

    r = run_cli(["convert", "7scenes", str(seq), str(tmp_path / "bag"), "--rate", "0.01"])
    assert r.returncode == 0, r.stderr
    b = BagSequence(tmp_path / "bag")
    assert abs(b[1].timestamp - b[0].timestamp - 100.0) < 1e-6
