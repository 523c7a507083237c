"""The fault matrix: bad maps, data, bags, arguments, configs, requests and signals, run against the
installed ``nr-reloc`` and ``reloc_node`` commands and a running node.

Every case states what must happen and records what did, with a verdict:

- ``ok``: the expected behaviour (a one-line error naming the file or option with the expected exit
  code, an answer with the reason, an untouched old output, ...);
- ``crash``: a traceback, an unexpected exit code or signal, a node that died;
- ``hang``: no answer or no exit within the case's timeout;
- ``silent_wrong``: success where an error was due, or an error that does not say what is wrong;
- ``data_loss``: an existing map or bag was changed or removed.

Writes bench/results/faults.json (``cases``, ``ok``, per case ``name``, ``category``, ``expected``,
``observed``, ``verdict``) and faults.md. ``--soak`` adds the soak (continuous mode at 30 Hz, ten
concurrent service callers every 30 s; 600 s unless ``--soak-seconds``) under ``soak``: the 7-Scenes
query frames 600-999 (every 8th) streamed to a node on the 7-Scenes map of frames 0-599, the same
frames relocalized offline first, in the same run, for the success rate the calls are held to.

    scripts/env.sh python bench/bench_faults.py [--soak [--soak-seconds S]] [--only SUBSTRING]
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

import fault_node  # noqa: E402
from bench.harness import SEVEN, SEVEN_SCENES_SPLIT, BenchRun, seven_scenes_map  # noqa: E402
from fault_inputs import SPEC, TINY, copy, damage_bag, damaged_maps, prepare, tree_snapshot, write_yaml  # noqa: E402
from fault_matrix import (NR_RELOC, RESULTS, WORK, Matrix, Run, error_verdict, signal_and_wait, spawn, stop,  # noqa: E402
                          results_document, wait_for_partial)


# ---------------------------------------------------------------------- the matrix
def run_matrix(mx: Matrix, p: dict[str, Path], work: Path) -> None:
    seq, tiny, good = p["seq"], p["tiny_yaml"], p["map"]

    # config
    for name, section, needle in [("config_map_network_5", {"network": 5}, "network"),
                                  ("config_map_training_epochs_x", {"training": {"epochs": "x"}}, "epochs"),
                                  ("config_map_unknown_key", {"tre": {}}, "tre"),
                                  ("config_map_lr_string", {"training": {"lr": "fast"}}, "lr")]:
        cfg = write_yaml(work / f"{name}.yaml", {**TINY, **section})
        mx.error_case(name, "config", "exit 1 before any stage, one line naming the file and key",
                      ["map", SPEC, work / f"out_{name}", "--config", cfg, "--no-progress"], 1, (str(cfg), needle))
    bad_yaml = work / "bad_yaml.yaml"
    bad_yaml.write_text("scene: [1, 2\n")
    mx.error_case("config_map_invalid_yaml", "config", "exit 1, one line naming the file",
                  ["map", SPEC, work / "out_yaml", "--config", bad_yaml], 1, (str(bad_yaml),))
    for name, body in [("config_reloc_seed_minus_1", "seed: -1\n"), ("config_reloc_covariance_floor_nan", "covariance_floor_m: .nan\n"),
                       ("config_reloc_covariance_floor_inf", "covariance_floor_m: .inf\n")]:
        f = work / f"{name}.yaml"
        f.write_text(body)
        mx.error_case(name, "config", "exit 1 at load, one line naming the key",
                      ["relocalize", good, SPEC, "--frames", "0", "--config", f], 1, (body.split(":")[0],))

    # map
    cfg_bad = write_yaml(work / "bad_epochs.yaml", {**TINY, "training": {"epochs": "x"}})
    broken = copy(seq, work / "seq_broken")
    (broken / "frame-000005.color.png").write_bytes(b"not a png")
    for name, args in [("map_overwrite_bad_sequence", ["map", work / "nothing", "MAP", "--config", tiny, "--overwrite"]),
                       ("map_overwrite_bad_config", ["map", SPEC, "MAP", "--config", cfg_bad, "--overwrite"]),
                       ("map_overwrite_fails_midway", ["map", broken, "MAP", "--config", tiny, "--overwrite"])]:
        m = copy(good, work / f"keep_{name}")
        mx.error_case(name, "map", "exit 1; the old map untouched, nothing left beside it",
                      [m if a == "MAP" else a for a in args] + ["--no-progress"], 1, (), untouched=m)
    other = work / "not_a_map"
    other.mkdir(exist_ok=True)
    (other / "precious.txt").write_text("keep me")
    mx.error_case("map_overwrite_foreign_folder", "map", "exit 1, the folder untouched",
                  ["map", SPEC, other, "--config", tiny, "--overwrite", "--no-progress"], 1, ("not an nr_reloc map",),
                  untouched=other)
    if mx.wanted("train_resume_keeps_recorded_schedule"):
        m = copy(good, work / "resume_map")
        before = tree_snapshot(m / "routing")
        r = Run(["train", m, "--resume", "--device", "cpu"], 600)
        same = tree_snapshot(m / "routing") == before
        v = "hang" if r.timed_out else ("crash" if r.rc != 0 else ("ok" if same and "already trained" in r.stdout else "data_loss"))
        mx.add("train_resume_keeps_recorded_schedule", "map",
               "exit 0, nothing retrained: the checkpoints' own 2 x 3 schedule is complete",
               r.describe() + f"; checkpoints unchanged: {same}", v)
    m = copy(good, work / "resume_map2")
    mx.error_case("train_resume_other_schedule_needs_flag", "map", "exit 1 naming --change-schedule, checkpoints untouched",
                  ["train", m, "--resume", "--epochs", "3", "--device", "cpu"], 1, ("--change-schedule",), untouched=m / "routing")
    mx.error_case("train_resume_other_settings_refused", "map", "exit 1 naming the setting, checkpoints untouched",
                  ["train", m, "--resume", "--frame-step", "2", "--device", "cpu"], 1, ("frame_step",), untouched=m / "routing")
    mx.error_case("train_on_a_folder_that_is_not_a_map", "map", "exit 1, nothing written into the folder",
                  ["train", other, "--sequence", SPEC, "--device", "cpu"], 1, ("not an nr_reloc map",), untouched=other)
    if mx.wanted("train_missing_dir_not_created"):
        r = Run(["train", work / "typo_map", "--device", "cpu"])
        v = error_verdict(r, 1, ("--sequence",))
        if (work / "typo_map").exists():
            v = "silent_wrong"
        mx.add("train_missing_dir_not_created", "map", "exit 1 naming --sequence, the folder not created",
               r.describe() + f"; created: {(work / 'typo_map').exists()}", v)
    for name, m, needle in damaged_maps(work, good):
        mx.error_case(f"map_damaged_{name}", "map", f"exit 1 at load, one line naming {needle}",
                      ["relocalize", m, SPEC, "--frames", "0"], 1, (needle,))

    # data
    jseq = copy(seq, work / "seq_jpeg")
    from nr_reloc.datasets.imageio import read_color, write_color

    for i in range(8):
        png = jseq / f"frame-{i:06d}.color.png"
        write_color(jseq / f"frame-{i:06d}.color.jpg", read_color(png))
        png.unlink()
    j = jseq / "frame-000002.color.jpg"
    j.write_bytes(j.read_bytes()[: j.stat().st_size // 2])
    mx.error_case("data_truncated_jpeg", "data", "exit 1 naming the truncated file",
                  ["convert", "7scenes", jseq, work / "out_jpeg"], 1, ("frame-000002.color.jpg", "truncated"))
    cseq = copy(seq, work / "seq_badpng")
    (cseq / "frame-000003.depth.png").write_bytes(b"\x89PNG garbage")
    mx.error_case("data_corrupt_png", "data", "exit 1 naming the file",
                  ["convert", "7scenes", cseq, work / "out_png"], 1, ("frame-000003.depth.png",))
    pseq = copy(seq, work / "seq_nanpose")
    (pseq / "frame-000004.pose.txt").write_text("nan " * 16)
    mx.error_case("data_nan_pose", "data", "exit 1 naming the pose file",
                  ["convert", "7scenes", pseq, work / "out_pose"], 1, ("frame-000004.pose.txt",))
    sseq = copy(seq, work / "seq_size")
    import cv2

    cv2.imwrite(str(sseq / "frame-000001.depth.png"), np.zeros((10, 10), np.uint16))
    mx.error_case("data_colour_depth_size_mismatch", "data", "exit 1 naming both files",
                  ["convert", "7scenes", sseq, work / "out_size"], 1, ("frame-000001",))
    mx.error_case("data_not_a_sequence", "data", "exit 1 saying which layouts are expected",
                  ["convert", "7scenes", work, work / "out_nothing"], 1, ())

    # CLI
    out = work / "cli_out"
    for name, args, needle in [
        ("cli_sequence_range_past_the_end", ["relocalize", good, f"{seq}:5000:6000"], "selects no frame"),
        ("cli_sequence_zero_step", ["relocalize", good, f"{seq}:1:2:0"], "step"),
        ("cli_eval_frames_zero_step", ["eval", good, seq, "--frames", "1:2:0", "--out", out], "--frames"),
        ("cli_eval_frames_past_the_end", ["eval", good, seq, "--frames", "5000:6000", "--out", out], "--frames"),
        ("cli_convert_frames_99999", ["convert", "7scenes", seq, out, "--frames", "99999"], "--frames"),
        ("cli_convert_frames_zero_step", ["convert", "7scenes", seq, out, "--frames", "0:5:0"], "--frames"),
        ("cli_convert_rate_1e-12", ["convert", "7scenes", seq, out, "--rate", "1e-12"], "--rate"),
        ("cli_convert_rate_0", ["convert", "7scenes", seq, out, "--rate", "0"], "--rate"),
        ("cli_convert_rate_inf", ["convert", "7scenes", seq, out, "--rate", "inf"], "--rate"),
        ("cli_replay_start_nan", ["replay", p["bag"], "--start", "nan"], "--start"),
        ("cli_replay_remap_invalid_topic", ["replay", p["bag"], "--remap", "/camera/color/image_raw:=/bad topic"], "topic name"),
        ("cli_replay_rate_negative", ["replay", p["bag"], "--rate", "-1"], "--rate"),
        ("cli_unknown_option", ["eval", good, seq, "--frobnicate"], "frobnicate"),
    ]:
        mx.error_case(name, "cli", "usage error: exit 2, one line", args, 2, (needle,))
    afile = work / "report.txt"
    afile.write_text("x")
    mx.error_case("cli_eval_out_existing_file", "cli", "exit 1 before any frame is relocalized",
                  ["eval", good, seq, "--out", afile], 1, ("--out",), untouched=None)
    full = work / "old_report"
    full.mkdir(exist_ok=True)
    (full / "summary.json").write_text("{}")
    mx.error_case("cli_eval_out_non_empty_folder", "cli", "exit 1 naming --overwrite, the folder untouched",
                  ["eval", good, seq, "--out", full], 1, ("--overwrite",), untouched=full)
    mx.error_case("cli_map_missing_config", "cli", "exit 1 naming the file",
                  ["map", SPEC, work / "out_cfg", "--config", work / "no.yaml"], 1, ("no.yaml",))

    # bags
    if mx.wanted("bag_chunks_carry_crcs"):
        from mcap.reader import make_reader
        from mcap.records import Chunk
        from mcap.data_stream import ReadDataStream
        from rosbags.rosbag2 import Reader

        f = next(p["bag"].glob("*.mcap"))
        with open(f, "rb") as fh:
            summ = make_reader(fh).get_summary()
            crcs = []
            for ci in summ.chunk_indexes:
                fh.seek(ci.chunk_start_offset + 9)
                crcs.append(Chunk.read(ReadDataStream(fh)).uncompressed_crc)
            fh.seek(0)
            n_mcap = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
        with Reader(p["bag"]) as rb:
            n_rb = rb.message_count
        ok = all(crcs) and n_mcap == n_rb > 0
        mx.add("bag_chunks_carry_crcs", "bag", "every chunk has a CRC; rosbags and mcap (validating) read every message",
               f"{len(crcs)} chunks, CRCs non-zero: {all(crcs)}; messages mcap {n_mcap}, rosbags {n_rb}",
               "ok" if ok else "silent_wrong")
    g = damage_bag(p["bag"], work / "bag_garbage", "garbage")
    mx.error_case("bag_64k_garbage_eval", "bag", "exit 1 naming the bag and the damaged chunk",
                  ["eval", good, "--bag", g, "--out", work / "rep_g"], 1, ("bag_garbage", "chunk at byte"))
    fl = damage_bag(p["bag"], work / "bag_flip", "flip")
    mx.error_case("bag_byte_flip_replay", "bag", "exit 1 naming the bag and the damaged chunk",
                  ["replay", fl, "--rate", "50"], 1, ("bag_flip", "corrupt"))
    mx.error_case("bag_byte_flip_convert_reader", "bag", "exit 1 naming the bag",
                  ["relocalize", good, "--bag", fl, "--frames", "0"], 1, ("bag_flip",))
    tr = damage_bag(p["bag"], work / "bag_truncated", "truncate")
    mx.error_case("bag_truncated", "bag", "exit 1 naming the bag", ["replay", tr], 1, ("bag_truncated",))
    nometa = copy(p["bag"], work / "bag_nometa")
    (nometa / "metadata.yaml").unlink()
    mx.error_case("bag_without_metadata", "bag", "exit 1 naming metadata.yaml", ["replay", nometa], 1, ("metadata.yaml",))
    exist = copy(p["bag"], work / "bag_existing")
    mx.error_case("bag_convert_onto_existing", "bag", "exit 1 naming --overwrite, the bag untouched",
                  ["convert", "7scenes", seq, exist], 1, ("--overwrite",), untouched=exist)

    map_set_cases(mx, p, work)
    signal_cases(mx, p, work)

    # node
    if mx.only is None or "node" in mx.only:
        for row in fault_node.node_cases(work, good, SPEC):
            if mx.wanted(row[0]):
                mx.add(*row)
        for name, mp, extra, needle in [
            ("node_start_damaged_tree", work / "dmg_tree_truncated", [], "tree.npz"),
            ("node_start_missing_map", work / "no_map_here", [], "no_map_here"),
            ("node_start_nan_leaf_means", work / "dmg_leaves_nan_means", [], "leaf_modes.npz"),
        ]:
            if mx.wanted(name):
                obs, v = fault_node.node_start_case(work, mp, extra, needle, name)
                mx.add(name, "node", f"exit 1 at start-up, one line naming {needle}", obs, v)
        for name, body, needle in [("node_start_relocalizer_seed_minus_1", "seed: -1\n", "seed"),
                                   ("node_start_relocalizer_covariance_floor_nan", "covariance_floor_m: .nan\n", "covariance_floor_m")]:
            if mx.wanted(name):
                f = work / f"{name}.yaml"
                f.write_text(body)
                obs, v = fault_node.node_start_case(work, good, ["-p", f"relocalizer_config:={f}"], needle, name)
                mx.add(name, "node", f"exit 1 at start-up naming {needle}", obs, v)


def map_set_cases(mx: Matrix, p: dict[str, Path], work: Path) -> None:
    """Bad map sets, against ``nr-reloc mapset`` / ``relocalize`` and the node's start-up: each refused
    with one line naming the file, no set written or changed."""
    import json
    import shutil

    from nr_reloc.mapdir import MANIFEST
    from nr_reloc.mapset import MAPSET_FILE, MapSet

    good = p["map"]
    if mx.wanted("mapset_create_with_a_missing_map"):
        target = work / "set_with_a_missing_map"
        shutil.rmtree(target, ignore_errors=True)
        r = Run(["mapset", "create", target, good, work / "no_map_here"])
        v = error_verdict(r, 1, ("no_map_here",))
        if target.exists():
            v = "silent_wrong"
        mx.add("mapset_create_with_a_missing_map", "mapset", "exit 1 naming the missing map, no set written",
               r.describe() + f"; set written: {target.exists()}", v)
    # One good set, and three broken ones made from it the way they arise: a map deleted after the set
    # was made, mapset.json edited by hand to hold one id twice, a map of another format version.
    ok_set = work / "set_ok"
    shutil.rmtree(ok_set, ignore_errors=True)
    MapSet.create(ok_set, [good], ids=["room"])
    gone = work / "set_map_gone"
    shutil.rmtree(gone, ignore_errors=True)
    doomed = copy(good, work / "map_to_delete")
    MapSet.create(gone, [doomed], ids=["room"])
    shutil.rmtree(doomed)
    twice = copy(ok_set, work / "set_one_id_twice")
    doc = json.loads((twice / MAPSET_FILE).read_text())
    doc["maps"].append(dict(doc["maps"][0]))
    (twice / MAPSET_FILE).write_text(json.dumps(doc))
    future = copy(good, work / "map_format_999")
    manifest = json.loads((future / MANIFEST).read_text())
    manifest["format_version"] = 999
    (future / MANIFEST).write_text(json.dumps(manifest))
    mx.error_case("mapset_map_deleted_after", "mapset", "exit 1 at load, one line naming mapset.json and the map",
                  ["relocalize", gone, SPEC, "--frames", "0"], 1, (str(gone / MAPSET_FILE), "map 'room'"))
    mx.error_case("mapset_one_id_twice", "mapset", "exit 1 at load, one line naming mapset.json and the id",
                  ["relocalize", twice, SPEC, "--frames", "0"], 1, (str(twice / MAPSET_FILE), "'room'"))
    mx.error_case("mapset_add_map_of_another_format_version", "mapset",
                  "exit 1 naming the map's manifest, the set untouched",
                  ["mapset", "add", ok_set, future, "--id", "future"], 1, (MANIFEST, "format"), untouched=ok_set)
    if mx.wanted("mapset_relocalize_unknown_map_id"):
        r = Run(["relocalize", ok_set, SPEC, "--frames", "0", "--map-id", "attic", "--json"])
        answer = next((ln for ln in r.stdout.splitlines() if ln.startswith("{")), "")
        failed = answer and not json.loads(answer)["success"] and "unknown_map" in answer and "'attic'" in answer
        v = ("hang" if r.timed_out else "crash" if "Traceback" in r.stderr or r.rc not in (0, 1)
             else "ok" if r.rc == 0 and failed else "silent_wrong")
        mx.add("mapset_relocalize_unknown_map_id", "mapset", "the frame fails with the reason unknown_map naming the id",
               f"exit {r.rc}: {json.loads(answer)['reason'][:200] if answer else r.last_line[:200]}", v)
    if mx.only is None or "node" in mx.only or "mapset" in mx.only:
        for name, set_dir, needle in [("node_start_map_set_with_a_deleted_map", gone, MAPSET_FILE),
                                      ("node_start_map_set_with_one_id_twice", twice, "two maps have the id")]:
            if mx.wanted(name):
                obs, v = fault_node.node_start_case(work, set_dir, [], needle, name)
                mx.add(name, "mapset", f"exit 1 at start-up, one line naming {needle}", obs, v)
        if mx.wanted("node_request_unknown_map_id"):
            obs, v = fault_node.node_unknown_map_case(work, ok_set)
            mx.add("node_request_unknown_map_id", "mapset",
                   "refused at once with the reason unknown_map naming the id; the node keeps answering", obs, v)


def signal_cases(mx: Matrix, p: dict[str, Path], work: Path) -> None:
    if mx.wanted("signal_sigterm_convert"):
        out = work / "sig_bag"
        proc = spawn(["convert", "7scenes", p["long_seq"], out], work / "sig_convert.log")
        part = wait_for_partial(work, "sig_bag", proc)
        if part is None:
            stop(proc)
            mx.add("signal_sigterm_convert", "signal", "exit 143, partial output removed", "conversion never started", "crash")
        else:
            rc, _ = signal_and_wait(proc, signal.SIGTERM, 15)
            left = part.exists() or out.exists()
            v = "hang" if rc is None else ("silent_wrong" if left else ("ok" if rc == 143 else "crash"))
            mx.add("signal_sigterm_convert", "signal", "exit 143, partial output removed",
                   f"exit {rc}; partial left: {part.exists()}, output: {out.exists()}", v)
    if mx.wanted("signal_sigkill_convert_then_reconvert"):
        out = work / "kill_bag"
        proc = spawn(["convert", "7scenes", p["long_seq"], out], work / "kill_convert.log")
        part = wait_for_partial(work, "kill_bag", proc)
        stop(proc)
        r = Run(["convert", "7scenes", p["seq"], out])
        cleaned = part is not None and not part.exists()
        v = "ok" if r.rc == 0 and cleaned and (out / "metadata.yaml").exists() else ("crash" if r.rc else "silent_wrong")
        mx.add("signal_sigkill_convert_then_reconvert", "signal", "the next conversion removes the leftover and succeeds",
               r.describe() + f"; leftover removed: {cleaned}", v)
    if mx.wanted("signal_sigterm_replay_slow_rate"):
        proc = spawn(["replay", p["bag"], "--rate", "0.002"], work / "sig_replay.log")
        time.sleep(8.0)
        if proc.poll() is not None:
            mx.add("signal_sigterm_replay_slow_rate", "signal", "exit within 0.5 s",
                   f"replay ended early ({proc.returncode})", "crash")
        else:
            rc, dt = signal_and_wait(proc, signal.SIGTERM, 30)
            v = "hang" if rc is None or dt > 0.5 else "ok"
            mx.add("signal_sigterm_replay_slow_rate", "signal", "exit within 0.5 s", f"exit {rc} after {dt:.2f} s", v)
    if mx.wanted("signal_sigint_replay"):
        proc = spawn(["replay", p["bag"], "--rate", "0.002"], work / "int_replay.log")
        time.sleep(8.0)
        rc, dt = signal_and_wait(proc, signal.SIGINT, 30)
        v = "hang" if rc is None or dt > 3.0 else ("ok" if rc in (0, 130) else "crash")
        mx.add("signal_sigint_replay", "signal", "clean exit within 3 s", f"exit {rc} after {dt:.2f} s", v)
    if mx.wanted("signal_sigterm_map_overwrite"):
        m = copy(p["map"], work / "sig_map")
        before = tree_snapshot(m)
        proc = spawn(["map", p["long_seq"], m, "--config", p["tiny_yaml"], "--overwrite", "--no-progress"],
                     work / "sig_map.log")
        end = time.monotonic() + 90
        while time.monotonic() < end and proc.poll() is None and not any(
                q.name.startswith(".sig_map.partial-") for q in work.iterdir()):
            time.sleep(0.05)
        time.sleep(1.0)
        rc, _ = signal_and_wait(proc, signal.SIGTERM, 30)
        same = tree_snapshot(m) == before
        left = [q.name for q in work.iterdir() if q.name.startswith(".sig_map.")]
        v = "hang" if rc is None else ("data_loss" if not same else ("silent_wrong" if left else ("ok" if rc == 143 else "crash")))
        mx.add("signal_sigterm_map_overwrite", "signal", "exit 143, the old map untouched, nothing left beside it",
               f"exit {rc}; map unchanged: {same}; leftovers: {left}", v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--soak", action="store_true", help="also run the soak (continuous 30 Hz node, 10 callers every 30 s)")
    ap.add_argument("--soak-seconds", type=float, default=600.0, help="soak length (default 600 s)")
    ap.add_argument("--soak-only", action="store_true", help="run only the soak")
    ap.add_argument("--only", help="run only the cases whose name holds one of these comma-separated texts")
    q = SEVEN_SCENES_SPLIT.query_frames
    ap.add_argument("--soak-data", type=Path, default=SEVEN,
                    help=f"7-Scenes sequence of the soak: its map is frames {SEVEN_SCENES_SPLIT.map_text} "
                         "(bench_relocalization's cached map)")
    ap.add_argument("--soak-frames", default=f"{q.start}:{q.stop}:8", help="the soak's streamed query frames, START:STOP:STEP")
    args = ap.parse_args()
    if not NR_RELOC.exists():
        print(f"{NR_RELOC} is missing: build the workspace first (scripts/bootstrap.sh)", file=sys.stderr)
        return 1
    run = BenchRun(__file__)
    t0 = time.monotonic()
    p = prepare(WORK)
    mx = Matrix(args.only)
    if not args.soak_only:
        run_matrix(mx, p, WORK)
    soak = None
    if args.soak or args.soak_only:
        soak_map = seven_scenes_map(args.soak_data)
        soak = fault_node.soak(WORK, soak_map, f"{args.soak_data}:{args.soak_frames}", args.soak_seconds)
    # A partial run (--only, --soak-only) leaves the committed results alone.
    out_dir = RESULTS if args.only is None and not args.soak_only else WORK / "results"
    doc, lines = results_document(mx.rows, soak, time.monotonic() - t0)
    run.write("faults", doc, lines, results_dir=out_dir)
    ok = sum(r["verdict"] == "ok" for r in mx.rows)
    print(f"{ok}/{len(mx.rows)} ok; wrote {out_dir / 'faults.json'} and faults.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
