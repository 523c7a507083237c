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
concurrent service callers every 30 s; 600 s unless ``--soak-seconds``) under ``soak``.

    scripts/env.sh python bench/bench_faults.py [--soak [--soak-seconds S]] [--only SUBSTRING]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

import fault_node  # noqa: E402
from fault_helpers import SPEC, TINY, build_tiny_map, tree_snapshot, write_seven_scenes  # noqa: E402
from node_helpers.ros_procs import new_domain_id, ros_env  # noqa: E402

NR_RELOC = ROOT / "install" / "nr_reloc" / "lib" / "nr_reloc" / "nr-reloc"
RESULTS = ROOT / "bench" / "results"
WORK = ROOT / "bench" / "work" / "faults"
VERDICTS = ("ok", "crash", "hang", "silent_wrong", "data_loss")


class Run:
    """Outcome of one command: exit code (None on timeout), output, seconds."""

    def __init__(self, args: list, timeout: float = 180.0, proc: subprocess.Popen | None = None):
        self.args = [str(a) for a in args]
        t0 = time.monotonic()
        self.timed_out = False
        try:
            r = subprocess.run([str(NR_RELOC), *self.args], capture_output=True, text=True, timeout=timeout,
                               env=ros_env(new_domain_id()), cwd=str(WORK))
            self.rc, self.stdout, self.stderr = r.returncode, r.stdout, r.stderr
        except subprocess.TimeoutExpired as e:
            self.rc, self.stdout, self.stderr, self.timed_out = None, str(e.stdout or ""), str(e.stderr or ""), True
        self.seconds = time.monotonic() - t0

    @property
    def last_line(self) -> str:
        lines = [ln for ln in self.stderr.strip().splitlines() if ln.strip() and not ln.startswith(("INFO ", "WARNING "))]
        return lines[-1] if lines else ""

    def describe(self) -> str:
        if self.timed_out:
            return f"no exit within the timeout ({self.seconds:.0f} s)"
        return f"exit {self.rc} in {self.seconds:.1f} s: {self.last_line[:240]}"


def error_verdict(r: Run, rc: int, needles: tuple[str, ...]) -> str:
    """Verdict of a command that must fail with exit ``rc`` and one line holding every needle."""
    if r.timed_out:
        return "hang"
    if "Traceback" in r.stderr or r.rc is None or r.rc < 0:
        return "crash"
    if r.rc == 0:
        return "silent_wrong"
    if r.rc != rc:
        return "crash"
    return "ok" if all(n in r.last_line for n in needles) else "silent_wrong"


class Matrix:
    def __init__(self, only: str | None):
        self.only = only
        self.rows: list[dict] = []

    def add(self, name: str, category: str, expected: str, observed: str, verdict: str) -> None:
        assert verdict in VERDICTS, verdict
        observed = observed.replace(str(ROOT) + "/", "")  # results name files relative to the repository
        self.rows.append({"name": name, "category": category, "expected": expected, "observed": observed,
                          "verdict": verdict})
        print(f"[{verdict:>12}] {category:6} {name}: {observed[:160]}", flush=True)

    def wanted(self, name: str) -> bool:
        return self.only is None or any(s in name for s in self.only.split(","))

    def error_case(self, name: str, category: str, expected: str, args: list, rc: int, needles: tuple[str, ...],
                   untouched: Path | None = None, timeout: float = 180.0) -> None:
        """A command that must fail (exit ``rc``, one line with ``needles``), leaving ``untouched`` as it was."""
        if not self.wanted(name):
            return
        before = tree_snapshot(untouched) if untouched is not None else None
        r = Run(args, timeout)
        verdict = error_verdict(r, rc, needles)
        obs = r.describe()
        if before is not None:
            after = tree_snapshot(untouched) if untouched.exists() else {}
            if after != before:
                verdict, obs = "data_loss", obs + f"; {untouched.name} changed ({len(before)} -> {len(after)} files)"
        self.add(name, category, expected, obs, verdict)


# ---------------------------------------------------------------------- inputs
def write_yaml(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


def prepare(work: Path) -> dict[str, Path]:
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    p = {"map": build_tiny_map(work / "map", epochs=2), "seq": write_seven_scenes(work / "seq", n=8)}
    p["tiny_yaml"] = write_yaml(work / "tiny.yaml", TINY)
    p["long_seq"] = write_seven_scenes(work / "long_seq", n=300, size="320x240", distinct=4)
    from nr_reloc.bags.convert import write_bag
    from nr_reloc.datasets import open_sequence

    p["bag"] = work / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=40,size=160x120"), p["bag"], progress=False)
    return p


def copy(src: Path, dst: Path) -> Path:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    return dst


def rewrite_npz(f: Path, **changes) -> None:
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update({k: (v(arrays[k]) if callable(v) else v) for k, v in changes.items()})
    np.savez(f, **arrays)


def damaged_maps(work: Path, good: Path) -> list[tuple[str, Path, str]]:
    """(case name, damaged map, file the error must name)."""
    import torch

    out = []

    def make(name, fn, needle):
        m = copy(good, work / f"dmg_{name}")
        fn(m)
        out.append((name, m, needle))

    make("leaves_zero_bytes", lambda m: (m / "leaves/leaf_modes.npz").write_bytes(b""), "leaf_modes.npz")
    make("tree_truncated", lambda m: (m / "tree/tree.npz").write_bytes((m / "tree/tree.npz").read_bytes()[:700]),
         "tree.npz")
    make("tree_wrong_shapes", lambda m: rewrite_npz(m / "tree/tree.npz", children=lambda c: c[:, :-1]), "tree.npz")
    make("leaves_nan_means", lambda m: rewrite_npz(m / "leaves/leaf_modes.npz", means=lambda a: np.full_like(a, np.nan)),
         "leaf_modes.npz")
    make("leaves_nan_covariances", lambda m: rewrite_npz(m / "leaves/leaf_modes.npz",
                                                         covariances=lambda a: np.full_like(a, np.nan)), "leaf_modes.npz")

    def fewer_leaves(m):
        f = m / "leaves/leaf_modes.npz"
        with np.load(f) as z:
            n = int(z["leaf_offsets"][-4])
        rewrite_npz(f, leaf_offsets=lambda a: a[:-3], leaf_point_counts=lambda a: a[:-3], uninformative=lambda a: a[:-3],
                    means=lambda a: a[:n], covariances=lambda a: a[:n], weights=lambda a: a[:n], support=lambda a: a[:n])

    make("leaf_ids_vs_tree", fewer_leaves, "leaf_modes.npz")

    def branching(m):
        f = m / "routing/level_1.pt"
        ck = torch.load(f, weights_only=True)
        ck["branching"] *= 2
        torch.save(ck, f)

    make("branching_vs_networks", branching, "level_1.pt")

    def nan_weights(m):
        f = m / "routing/level_0.pt"
        ck = torch.load(f, weights_only=True)
        k = next(k for k, v in ck["model"].items() if v.is_floating_point())
        ck["model"][k] = torch.full_like(ck["model"][k], float("nan"))
        torch.save(ck, f)

    make("network_nan_weights", nan_weights, "level_0.pt")

    def pickle_checkpoint(m):
        import pickle

        class Evil:
            def __reduce__(self):
                return (os.system, ("touch pwned",))

        (m / "routing/level_0.pt").write_bytes(pickle.dumps({"x": Evil()}))

    make("checkpoint_executing_pickle", pickle_checkpoint, "level_0.pt")
    make("manifest_missing", lambda m: (m / "manifest.json").unlink(), "manifest.json")

    def version(m):
        d = json.loads((m / "manifest.json").read_text())
        d["format_version"] = 99
        (m / "manifest.json").write_text(json.dumps(d))

    make("manifest_format_version", version, "manifest.json")
    make("scene_points_missing", lambda m: (m / "scene/points.npz").unlink(), "points.npz")
    return out


def damage_bag(src: Path, dst: Path, how: str) -> Path:
    copy(src, dst)
    m = next(dst.glob("*.mcap"))
    data = bytearray(m.read_bytes())
    if how == "garbage":
        mid = len(data) // 2
        data[mid:mid + 65536] = np.random.default_rng(0).integers(0, 256, 65536, dtype=np.uint8).tobytes()
    elif how == "flip":
        data[len(data) // 3] ^= 0x04
    elif how == "truncate":
        data = data[: len(data) // 2]
    m.write_bytes(bytes(data))
    return dst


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


def wait_for_partial(parent: Path, name: str, proc: subprocess.Popen, timeout: float = 90.0) -> Path | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        parts = [q for q in parent.iterdir() if q.name.startswith(f".{name}.partial-")]
        if parts and any(f.stat().st_size > 1_000_000 for f in parts[0].rglob("*.mcap")):
            return parts[0]
        time.sleep(0.02)
    return None


def spawn(args: list, log: Path) -> subprocess.Popen:
    return subprocess.Popen([str(NR_RELOC), *map(str, args)], stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            env=ros_env(new_domain_id()), cwd=str(WORK))


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)


def signal_and_wait(proc: subprocess.Popen, sig: int, timeout: float) -> tuple[int | None, float]:
    """Send ``sig``; (exit code or None when it did not exit within ``timeout`` (then killed), seconds to exit)."""
    t0 = time.monotonic()
    os.kill(proc.pid, sig)
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        rc = None
        stop(proc)
    return rc, time.monotonic() - t0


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


def write_results(rows: list[dict], soak: dict | None, command: str, seconds: float) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    ok = sum(r["verdict"] == "ok" for r in rows)
    doc = {"command": command, "machine": f"{platform.machine()}, {os.cpu_count()} cores", "seconds": round(seconds, 1),
           "cases": len(rows), "ok": ok,
           "by_verdict": {v: sum(r["verdict"] == v for r in rows) for v in VERDICTS},
           "by_category": {c: f"{sum(r['verdict'] == 'ok' for r in rows if r['category'] == c)}/"
                              f"{sum(r['category'] == c for r in rows)}" for c in dict.fromkeys(r["category"] for r in rows)},
           "results": rows}
    if soak is not None:
        doc["soak"] = soak
    (RESULTS / "faults.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = ["# Fault matrix", "", f"`{command}` ({doc['machine']}, {seconds:.0f} s): **{ok}/{len(rows)} ok**; "
             + ", ".join(f"{v} {n}" for v, n in doc["by_verdict"].items() if n), "",
             "| case | category | expected | verdict | observed |", "|---|---|---|---|---|"]
    for r in rows:
        obs = r["observed"].replace("|", "\\|")[:180]
        lines.append(f"| {r['name']} | {r['category']} | {r['expected']} | {r['verdict']} | {obs} |")
    if soak is not None:
        lines += ["", "## Soak", "", "| figure | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in soak.items() if k != "call_log"]
    (RESULTS / "faults.md").write_text("\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--soak", action="store_true", help="also run the soak (continuous 30 Hz node, 10 callers every 30 s)")
    ap.add_argument("--soak-seconds", type=float, default=600.0, help="soak length (default 600 s)")
    ap.add_argument("--soak-only", action="store_true", help="run only the soak")
    ap.add_argument("--only", help="run only the cases whose name holds one of these comma-separated texts")
    args = ap.parse_args()
    if not NR_RELOC.exists():
        print(f"{NR_RELOC} is missing: build the workspace first (scripts/bootstrap.sh)", file=sys.stderr)
        return 1
    command = "scripts/env.sh python bench/bench_faults.py" + "".join(
        f" {a}" for a in sys.argv[1:])
    t0 = time.monotonic()
    p = prepare(WORK)
    mx = Matrix(args.only)
    if not args.soak_only:
        run_matrix(mx, p, WORK)
    soak = fault_node.soak(WORK, p["map"], SPEC, args.soak_seconds) if args.soak or args.soak_only else None
    write_results(mx.rows, soak, command, time.monotonic() - t0)
    ok = sum(r["verdict"] == "ok" for r in mx.rows)
    print(f"{ok}/{len(mx.rows)} ok; wrote {RESULTS / 'faults.json'} and faults.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
