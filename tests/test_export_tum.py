"""`hyloc export tum`: TUM trajectories of the estimate and the ground truth of a real regression recording
(a kidnap: large errors, then re-localised), read back exactly, and scored by evo (`evo_ape`, a subprocess of
the venv's bin) in agreement with hyloc's own translation errors (services/evaluate's frame_errors and
error_stats) at matching stamps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from common import topics
from common.geometry import Pose
from common.messages import PoseEstimate, PoseStamped, decode_message
from common.recording import RecordingWriter, read_recording
from services.evaluate.system1 import error_stats, frame_errors
from services.export.__main__ import main as export_main

RECORDING = Path(__file__).resolve().parents[1] / "recordings" / "regression" / "tiny_kidnap.mcap"
EVO_APE = Path(sys.executable).parent / "evo_ape"


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """stamps (N,) int ns parsed exactly from the text, and (N, 7) x y z qx qy qz qw."""
    rows = [line.split() for line in path.read_text().splitlines()]
    assert all(len(r) == 8 for r in rows)
    stamps = np.array([int(s.replace(".", "")) for s, *_ in rows], np.int64)  # 'sec.nnnnnnnnn' -> ns
    return stamps, np.array([[float(v) for v in r[1:]] for r in rows])


def own_errors() -> dict[int, float]:
    """hyloc's translation error (services/evaluate's frame_errors) of every estimate with a pose, at its scan's
    stamp, from the decoded messages."""
    gt: dict[int, np.ndarray] = {}
    est: dict[int, Pose] = {}
    for rec in read_recording(RECORDING, keys=[topics.key(topics.GROUND_TRUTH), topics.key(topics.MCL_POSE)]):
        m = decode_message(rec.payload)
        if isinstance(m, PoseStamped):
            gt[m.stamp_ns] = m.T_map_base.matrix()
        elif isinstance(m, PoseEstimate) and m.T_map_base is not None:
            est[m.source_stamp_ns] = m.T_map_base
    stamps = sorted(est)
    trans, _ = frame_errors(np.array([est[t].position for t in stamps]), np.array([est[t].quaternion for t in stamps]),
                            np.array([gt[t] for t in stamps]))
    return dict(zip(stamps, trans.tolist(), strict=True))


def recorded_counts() -> tuple[int, int, int]:
    """(ground-truth poses, estimates with a pose, estimates without one) in the recording, counted from it
    (the regression set is regenerated after filter changes: its length is not a constant of this test)."""
    n_gt = n_pose = n_none = 0
    for rec in read_recording(RECORDING, keys=[topics.key(topics.GROUND_TRUTH), topics.key(topics.MCL_POSE)]):
        m = decode_message(rec.payload)
        if isinstance(m, PoseStamped):
            n_gt += 1
        elif isinstance(m, PoseEstimate):
            n_pose, n_none = (n_pose + 1, n_none) if m.T_map_base is not None else (n_pose, n_none + 1)
    return n_gt, n_pose, n_none


@pytest.fixture(scope="module")
def exports(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("tum")
    gt, est = d / "gt.txt", d / "est.txt"
    assert export_main(["tum", str(RECORDING), "--key", "ground_truth", str(gt)]) == 0
    assert export_main(["tum", str(RECORDING), "--key", topics.key(topics.MCL_POSE), str(est)]) == 0
    return gt, est


def test_tum_files_hold_the_recorded_poses(exports: tuple[Path, Path]) -> None:
    gt_path, est_path = exports
    errors = own_errors()
    n_gt, n_pose, n_none = recorded_counts()
    assert n_none >= 1 and n_pose > 20  # the initialising estimates have no pose and are left out
    stamps, rows = read_tum(est_path)
    assert list(stamps) == sorted(errors) and len(stamps) == n_pose
    gt_stamps, gt_rows = read_tum(gt_path)
    assert len(gt_stamps) == n_gt and np.all(np.diff(gt_stamps) > 0)
    at = {int(t): r for t, r in zip(gt_stamps, gt_rows, strict=True)}
    got = np.array([np.linalg.norm(r[:3] - at[int(t)][:3]) for t, r in zip(stamps, rows, strict=True)])
    np.testing.assert_allclose(got, [errors[t] for t in sorted(errors)], atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 3:], axis=1), 1.0, atol=1e-8)


def test_evo_ape_agrees_with_hyloc_errors(exports: tuple[Path, Path], tmp_path: Path) -> None:
    gt_path, est_path = exports
    res = tmp_path / "ape.zip"
    env = {**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"}  # evo writes its settings under ~/.evo
    run = subprocess.run([str(EVO_APE), "tum", str(gt_path), str(est_path), "--save_results", str(res),
                          "--no_warnings"], capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "APE w.r.t. translation part (m)" in run.stdout
    with zipfile.ZipFile(res) as z:
        stats = json.loads(z.read("stats.json"))
        with z.open("error_array.npy") as f:
            evo_errors = np.load(f)
        with z.open("timestamps.npy") as f:
            evo_stamps = np.load(f)
    mine = own_errors()
    stamps = sorted(mine)
    ours = np.array([mine[t] for t in stamps])
    # evo matched every estimate to the ground truth at the same stamp (the stamps survive the text exactly)
    np.testing.assert_allclose(evo_stamps, np.array(stamps) / 1e9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(evo_errors, ours, atol=1e-6)
    table = error_stats(ours, np.zeros_like(ours))  # hyloc's Table I figures of these frames
    assert stats["mean"] == pytest.approx(table["mean_trans_m"], abs=1e-6)
    assert stats["median"] == pytest.approx(table["median_trans_m"], abs=1e-6)
    for name, value in (("rmse", np.sqrt(np.mean(ours**2))), ("max", ours.max()), ("min", ours.min())):
        assert stats[name] == pytest.approx(value, abs=1e-6), name
    assert stats["max"] > 5.0 > stats["median"]  # the kidnap is in there: far off, then back


def test_a_key_without_poses_or_absent_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert export_main(["tum", str(RECORDING), "--key", "bev", str(tmp_path / "a.txt")]) == 1
    err = capsys.readouterr().err
    assert "--key bev: expected one of the recording's keys" in err and "hyloc/robot0/mcl/pose" in err
    assert export_main(["tum", str(RECORDING), "--key", "lidar/points", str(tmp_path / "b.txt")]) == 1
    assert "no pose to export (schemas ['PointCloud']" in capsys.readouterr().err
    assert not (tmp_path / "a.txt").exists() and not (tmp_path / "b.txt").exists()


def test_a_message_on_the_wrong_key_is_not_exported(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                    caplog: pytest.LogCaptureFixture) -> None:
    # the estimates plus a ground truth sent on mcl/pose: the trajectory holds the estimates only
    src, out = tmp_path / "in.mcap", tmp_path / "est.txt"
    key = topics.key(topics.MCL_POSE)
    stray = next(decode_message(r.payload) for r in read_recording(RECORDING, keys=[topics.key(topics.GROUND_TRUTH)]))
    assert isinstance(stray, PoseStamped)
    with RecordingWriter(src) as w:
        for rec in read_recording(RECORDING, keys=[key]):
            w.write(rec.key, rec.payload, rec.encoding, rec.log_time_ns)
        w.write(key, stray.encode(), stray.encoding(), rec.log_time_ns + 1)
    assert export_main(["tum", str(src), "--key", "mcl/pose", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"export tum: {recorded_counts()[1]} poses" in printed and "failed to decode 1)" in printed, printed
    assert (f"in.mcap: {key}: 1 message(s) failed to decode, first: PoseEstimate.schema: expected 'PoseEstimate', "
            "found 'PoseStamped'") in caplog.text, caplog.text  # the warning names the file, the key and why
    stamps, _ = read_tum(out)
    assert list(stamps) == sorted(own_errors())  # the estimates with a pose, not the stray ground truth
