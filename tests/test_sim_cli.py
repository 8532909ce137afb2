"""`hyloc sim` end to end on the tiny preset: files, determinism, and reading them back."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from common.geometry import F_NED_TO_REP103
from common.nclt import NcltSession, available_dates, read_velodyne_sync
from services.sim.__main__ import main
from services.sim.config import config_for
from services.sim.core import build, iter_scans, session_scene

TWO = ["2012-01-15", "2012-08-20"]


def _digest(root: Path, dates: list[str]) -> dict[str, str]:
    out = {}
    for d in dates:
        files = sorted((root / d).rglob("*")) + [root / "ground_truth" / f"groundtruth_{d}.csv",
                                                  root / "ground_truth_cov" / f"cov_{d}.csv"]
        for f in files:
            if f.is_file():
                out[str(f.relative_to(root))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def full_tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tiny_full")
    assert main(["--preset", "tiny", "--out", str(root), "--seed", "3", "--no-progress"]) == 0
    return root


def test_writes_all_sixteen_sessions_and_the_manifest(full_tiny: Path) -> None:
    dates = available_dates(full_tiny)
    assert len(dates) == 16
    m = json.loads((full_tiny / "sim_world.json").read_text())
    assert m["preset"] == "tiny" and m["seed"] == 3
    assert len(m["split"]["train"]) == 8 and len(m["split"]["test"]) == 8
    assert {s["date"] for s in m["sessions"]} == set(dates)
    assert m["world"]["buildings"] > 0 and m["world"]["extent_ned_m"]["north_max"] > 0
    png = (full_tiny / "sim_map.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_same_seed_same_bytes_and_subsets_match(full_tiny: Path, tmp_path: Path) -> None:
    assert main(["--preset", "tiny", "--out", str(tmp_path), "--seed", "3", "--no-progress",
                 "--sessions", *TWO]) == 0
    a, b = _digest(full_tiny, TWO), _digest(tmp_path, TWO)
    assert len(a) > 40 and a == b
    m = json.loads((tmp_path / "sim_world.json").read_text())
    assert [s["date"] for s in m["sessions"]] == TWO


def test_other_seed_other_world_and_refuses_to_mix(full_tiny: Path, tmp_path: Path) -> None:
    assert main(["--preset", "tiny", "--out", str(tmp_path), "--seed", "4", "--no-progress",
                 "--sessions", TWO[0]]) == 0
    assert _digest(full_tiny, TWO[:1]) != _digest(tmp_path, TWO[:1])
    # Writing another world into the same root is refused (exit code 1).
    assert main(["--preset", "tiny", "--out", str(tmp_path), "--seed", "5", "--no-progress",
                 "--sessions", TWO[0]]) == 1


def test_refuses_to_write_into_foreign_nclt_data(tmp_path: Path) -> None:
    (tmp_path / "2012-01-15" / "velodyne_sync").mkdir(parents=True)
    (tmp_path / "2012-01-15" / "velodyne_sync" / "1326000000000000.bin").write_bytes(b"\0" * 8)
    assert main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--sessions", "2012-01-15"]) == 1
    assert (tmp_path / "2012-01-15" / "velodyne_sync" / "1326000000000000.bin").exists()


def test_bad_arguments_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--preset", "tiny", "--out", str(tmp_path), "--sessions", "2013-01-10"]) == 1
    assert "not in the split" in capsys.readouterr().err
    assert main(["--preset", "tiny"]) == 1
    assert "--out" in capsys.readouterr().err
    assert main(["--preset", "tiny", "--dump-config"]) == 0
    assert json.loads(capsys.readouterr().out)["lidar"]["azimuth_step_deg"] == 1.5


def test_reader_gets_back_exactly_what_was_simulated(full_tiny: Path) -> None:
    cfg = config_for("tiny", seed=3)
    world, plans = build(cfg)
    for date in TWO:
        plan = plans[date]
        s = NcltSession.open(full_tiny, date)
        assert len(s) == plan.n_scans and sum(s.skipped.values()) == 0
        assert np.array_equal(s.utimes, plan.scan_utime)
        assert np.array_equal(s.stamps_ns, plan.scan_utime * 1000)
        assert np.allclose(s.T_map_base, plan.T_map_base_scans, atol=1e-9)
        assert np.allclose(s.T_odom_base, plan.T_odom_base_scans, atol=1e-9)
        assert np.allclose(s.odometry_relative().T, plan.T_odom_base_scans, atol=1e-9)
        assert np.allclose(s.ground_truth.T, plan.trajectory.T_map_base, atol=1e-9)
        scene = session_scene(world, cfg, plan.spec)
        for (utime, scan), k in zip(iter_scans(scene, plan, cfg, start=3, stop=6), range(3, 6), strict=True):
            got = s.scan(k)
            assert got.utime == utime
            expect_base = scan.points_body_ned @ F_NED_TO_REP103.T
            assert np.max(np.abs(got.points_base - expect_base)) <= 0.0025 + 1e-5
            assert np.array_equal(got.intensity, scan.intensity)
            assert np.array_equal(got.laser_id, scan.laser_id)


def test_scans_hold_points_from_all_lasers_and_ground(full_tiny: Path) -> None:
    s = NcltSession.open(full_tiny, "2012-06-15")
    pts, _inten, laser = read_velodyne_sync(s.scan_path(len(s) // 2))
    assert len(pts) > 2000
    assert set(np.unique(laser).tolist()) >= set(range(0, 32, 2))  # every downward laser
    assert np.min(pts[:, 2]) < -0.2  # ground below base_link


def test_run_options_are_in_the_dump_but_not_in_the_world_manifest(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """--no-progress is config (the `run` section: --dump-config shows it, --config reads it back), and the
    world manifest sim_world.json does not depend on it (display options are not the world)."""
    assert main(["--preset", "tiny", "--out", str(tmp_path / "a"), "--no-progress", "--dump-config"]) == 0
    dumped = capsys.readouterr().out
    doc = json.loads(dumped)
    assert doc["run"]["progress"] is False
    cfg_file = tmp_path / "dumped.json"
    cfg_file.write_text(dumped)
    assert main(["--config", str(cfg_file), "--dump-config"]) == 0
    assert json.loads(capsys.readouterr().out) == doc
    for name, flags in (("a", ["--no-progress"]), ("b", [])):
        assert main(["--preset", "tiny", "--out", str(tmp_path / name), "--sessions", TWO[0], *flags]) == 0
    capsys.readouterr()
    a, b = (json.loads((tmp_path / n / "sim_world.json").read_text()) for n in ("a", "b"))
    assert "run" not in a and "progress" not in json.dumps(a)
    for m in (a, b):  # where it was written is the only difference allowed
        m.pop("out", None)
        m.get("config", {}).pop("out", None)
    assert a == b
