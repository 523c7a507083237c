"""Recording evaluation results as an MCAP bag: ResultRecorder on synthetic results read back with
rosbags and mcap, and ``nr-reloc eval --record`` on a converted query bag."""

import json

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages (rclpy, geometry_msgs, sensor_msgs) are not importable")

from nr_reloc.bags.convert import STAMP_BASE_S, typestore  # noqa: E402
from nr_reloc.bags.reader import bag_custom_data  # noqa: E402
from nr_reloc.bags.record import (  # noqa: E402
    CLOUD_TYPE, ESTIMATE_TOPIC, GROUND_TRUTH_TOPIC, IMAGE_TOPIC, INLIERS_TOPIC, OUTLIERS_TOPIC, POSE_COV_TYPE,
    RECORDED_TOPICS, ResultRecorder,
)
from nr_reloc.bags.topics import CAMERA_FRAME, MAP_FRAME, BagError  # noqa: E402
from nr_reloc.camera import Intrinsics  # noqa: E402
from nr_reloc.cli import main  # noqa: E402
from nr_reloc.frame import Frame  # noqa: E402
from nr_reloc.geometry import quat_wxyz_to_matrix, se3_exp, transform_points  # noqa: E402
from nr_reloc.result import RelocalizationResult  # noqa: E402
from nr_reloc.rosmsg import cloud_to_points  # noqa: E402
from test_bags import read_with_mcap  # noqa: E402
from test_eval_cli import seq_and_map  # noqa: E402,F401  (module fixture: tiny 7-Scenes-layout sequence + map)

INTR = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)


def _stamp_ns(i: int) -> int:
    return int(round((STAMP_BASE_S + i / 30.0) * 1e9))


def _synthetic(seed: int = 0):
    """Three frames: accepted with ground truth, rejected (a candidate pose) with ground truth,
    accepted without ground truth and without outliers."""
    rng = np.random.default_rng(seed)
    frames, results = [], []
    for i, (ok, has_gt, n_in, n_out) in enumerate([(True, True, 5, 3), (False, True, 4, 6), (True, False, 7, 0)]):
        T_gt = se3_exp(np.concatenate([rng.normal(size=3), rng.normal(size=3) * 0.5]))
        T_est = T_gt @ se3_exp(np.concatenate([rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.01]))
        color = rng.integers(0, 256, size=(INTR.height, INTR.width, 3), dtype=np.uint8)
        depth = np.full((INTR.height, INTR.width), 1.5, np.float32)
        frames.append(Frame(color, depth, INTR, T_gt if has_gt else None, f"frame-{i:06d}", _stamp_ns(i) / 1e9))
        cov = np.diag(rng.uniform(1e-4, 1e-2, size=6))
        cov[0, 1] = cov[1, 0] = 1e-5
        results.append(RelocalizationResult(
            success=ok, reason="ok" if ok else "too few inliers", T_world_cam=T_est, covariance=cov,
            inlier_points_cam=rng.normal(size=(n_in, 3)).astype(np.float32) + [0, 0, 2],
            inlier_colors=rng.integers(0, 256, size=(n_in, 3), dtype=np.uint8),
            outlier_points_cam=rng.normal(size=(n_out, 3)).astype(np.float32) + [0, 0, 2],
            outlier_colors=rng.integers(0, 256, size=(n_out, 3), dtype=np.uint8),
            n_inliers=n_in, n_outliers=n_out,
        ))
    return frames, results


def _read_with_rosbags(bag):
    from rosbags.rosbag2 import Reader

    ts = typestore()
    out, types = {}, {}
    with Reader(bag) as reader:
        for conn, t, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append((t, msg))
            types[conn.topic] = conn.msgtype
    return out, types


def _ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_recorder_round_trip_rosbags_and_mcap(tmp_path):
    frames, results = _synthetic()
    bag = tmp_path / "rec"
    with ResultRecorder(bag, info={"method": "synthetic"}) as rec:
        for f, r in zip(frames, results):
            rec.add(f, r)
    assert (rec.stats.frames, rec.stats.poses, rec.stats.ground_truth) == (3, 2, 2)
    assert not list(tmp_path.glob(".rec.partial-*"))

    by, types = _read_with_rosbags(bag)
    assert types == RECORDED_TOPICS
    counts = {topic: len(by.get(topic, [])) for topic in RECORDED_TOPICS}
    assert counts == {IMAGE_TOPIC: 3, GROUND_TRUTH_TOPIC: 2, ESTIMATE_TOPIC: 2, INLIERS_TOPIC: 2, OUTLIERS_TOPIC: 2}
    for topic, msgs in by.items():
        for t, msg in msgs:
            assert _ns(msg.header) == t  # log time = header stamp
    assert [t for t, _ in by[IMAGE_TOPIC]] == [_stamp_ns(i) for i in range(3)]
    assert [t for t, _ in by[ESTIMATE_TOPIC]] == [_stamp_ns(0), _stamp_ns(2)]  # the rejected frame has no pose
    assert [t for t, _ in by[GROUND_TRUTH_TOPIC]] == [_stamp_ns(0), _stamp_ns(1)]

    for t, img in by[IMAGE_TOPIC]:
        i = [_stamp_ns(k) for k in range(3)].index(t)
        assert img.encoding == "rgb8" and img.header.frame_id == CAMERA_FRAME
        assert np.array_equal(np.asarray(img.data).reshape(INTR.height, INTR.width, 3), frames[i].color)

    for (t, msg), k in zip(by[ESTIMATE_TOPIC], (0, 2)):
        assert msg.header.frame_id == MAP_FRAME
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        T = results[k].T_world_cam
        np.testing.assert_allclose([p.x, p.y, p.z], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_wxyz_to_matrix(np.array([q.w, q.x, q.y, q.z])), T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(np.asarray(msg.pose.covariance).reshape(6, 6), results[k].covariance)
    _, gt = by[GROUND_TRUTH_TOPIC][1]
    np.testing.assert_allclose([gt.pose.position.x, gt.pose.position.y, gt.pose.position.z], frames[1].T_world_cam[:3, 3], atol=1e-12)

    for topic, pts_attr, col_attr in ((INLIERS_TOPIC, "inlier_points_cam", "inlier_colors"), (OUTLIERS_TOPIC, "outlier_points_cam", "outlier_colors")):
        for (t, cloud), k in zip(by[topic], (0, 2)):
            assert cloud.header.frame_id == MAP_FRAME
            pts, col = cloud_to_points(cloud)
            r = results[k]
            assert cloud.width == len(getattr(r, pts_attr))
            # moved into the map frame with the accepted pose
            np.testing.assert_allclose(pts, transform_points(r.T_world_cam, getattr(r, pts_attr).astype(np.float64)), atol=1e-5)
            assert np.array_equal(col, getattr(r, col_attr))
    assert [c.width for _, c in by[OUTLIERS_TOPIC]] == [3, 0]

    mc = read_with_mcap(bag)
    assert {topic: len(msgs) for topic, msgs in mc.items()} == {t: n for t, n in counts.items() if n}
    assert [_ns(m.header) for m in mc[IMAGE_TOPIC]] == [_stamp_ns(i) for i in range(3)]
    m0 = mc[ESTIMATE_TOPIC][0]
    np.testing.assert_allclose([m0.pose.pose.position.x, m0.pose.pose.position.y, m0.pose.pose.position.z], results[0].T_world_cam[:3, 3], atol=1e-12)
    assert [m.width for m in mc[INLIERS_TOPIC]] == [5, 7]
    assert [f.name for f in mc[INLIERS_TOPIC][0].fields] == ["x", "y", "z", "rgb"]

    custom = bag_custom_data(bag)
    assert json.loads(custom["nr_reloc.frame_ids"]) == ["frame-000000", "frame-000001", "frame-000002"]
    assert json.loads(custom["nr_reloc.recorded"]) == {"method": "synthetic"}


def test_recorder_refuses_existing_output_and_discards_on_error(tmp_path):
    frames, results = _synthetic(1)
    bag = tmp_path / "rec"
    with ResultRecorder(bag) as rec:
        rec.add(frames[0], results[0])
    with pytest.raises(BagError, match="exists already"):
        ResultRecorder(bag)
    with pytest.raises(RuntimeError):
        with ResultRecorder(bag, overwrite=True) as rec:
            rec.add(frames[1], results[1])
            raise RuntimeError("evaluation failed")
    # the old bag is untouched and no temporary directory is left
    assert json.loads(bag_custom_data(bag)["nr_reloc.frame_ids"]) == ["frame-000000"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]
    with ResultRecorder(bag, overwrite=True) as rec:
        rec.add(frames[2], results[2])
    assert json.loads(bag_custom_data(bag)["nr_reloc.frame_ids"]) == ["frame-000002"]
    with pytest.raises(BagError, match="closed"):
        rec.add(frames[0], results[0])
    not_a_bag = tmp_path / "notes"
    not_a_bag.mkdir()
    (not_a_bag / "a.txt").write_text("x")
    with pytest.raises(BagError, match="not a bag directory"):
        ResultRecorder(not_a_bag, overwrite=True)


def test_eval_cli_record_from_a_bag(seq_and_map, tmp_path, capsys):
    from nr_reloc.bags.convert import convert_sequence

    seq, map_dir = seq_and_map
    query = tmp_path / "query_bag"
    convert_sequence(seq, query, indices=[8, 9, 10], progress=False)
    rec = tmp_path / "results_bag"
    args = ["eval", str(map_dir), "--bag", str(query), "--frames", "0:2", "--method", "baseline",
            "--out", str(tmp_path / "out"), "--no-progress", "--record", str(rec)]
    assert main(args) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["n_success"] >= 1  # so the pose and cloud checks below see messages
    assert "recorded 2 frames" in capsys.readouterr().out

    by, _ = _read_with_rosbags(rec)
    query_msgs, _ = _read_with_rosbags(query)
    # stamps are the query bag's own stamps
    assert [t for t, _ in by[IMAGE_TOPIC]] == [t for t, _ in query_msgs[IMAGE_TOPIC][:2]]
    assert len(by[GROUND_TRUTH_TOPIC]) == 2
    assert len(by.get(ESTIMATE_TOPIC, [])) == summary["n_success"]
    assert len(by.get(INLIERS_TOPIC, [])) == summary["n_success"]
    assert json.loads(bag_custom_data(rec)["nr_reloc.frame_ids"]) == ["frame-000008", "frame-000009"]
    assert {m.header.frame_id for _, m in by.get(INLIERS_TOPIC, [])} <= {MAP_FRAME}

    # an existing recording is refused (one line, exit 1) and left as it was
    before = sorted((p.name, p.stat().st_mtime_ns) for p in rec.iterdir())
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "exists already" in err and "--overwrite" in err and "Traceback" not in err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in rec.iterdir()) == before
    assert main(args[:-2] + ["--frames", "2", "--record", str(rec), "--overwrite"]) == 0
    assert json.loads(bag_custom_data(rec)["nr_reloc.frame_ids"]) == ["frame-000010"]
