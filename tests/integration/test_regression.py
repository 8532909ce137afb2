"""Regression (DESIGN §6): each committed recording's inputs, replayed under --lockstep through a fresh
`hyloc mcl` with the committed map, give the recorded poses: the same status for every scan, position within
1 mm, rotation within 0.01°. And each recording covers what it claims (tests.support.make_regression:
tiny_pose tracks; tiny_kidnap goes initialising -> converging -> localised -> lost -> localised). System 1 in
the loop: tiny_gp_kidnap's inputs (scans and odometry only) replayed through fresh `hyloc bev`, `hyloc gp serve`
with the committed model and `hyloc mcl --init gp` give the recorded BEVs (exactly) and seeds (1e-5 m), and a
filter that goes converging -> localised -> lost -> localised, localised near the truth; its recorded seeds
replayed through `hyloc mcl` give its recorded poses as above. (The poses of the whole pipeline are not
compared to 1 mm: float32 kernels differ by CPU, and seeds within 1e-5 m of the recorded ones, made on an
Intel Xeon, flipped one `localised` by an update on an AMD EPYC: the particle filter's discrete choices
amplify the last bits. The filter's own regression, on the recorded seeds, is exact on both.) Only
committed files are used: no simulator run. Regenerate with `python -m tests.support.make_regression`
after an intentional change of the filter."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from common import topics
from common.geometry import rotation_angle
from common.gp_checkpoint import load_checkpoint
from common.messages import BevImage, Odometry, PointCloud, PoseEstimate, PoseSeed, PoseStamped
from common.ndt_map import NdtMap
from common.recording import read_recording
from services.mcl.config import MclConfig
from tests.support.make_regression import (
    KIDNAP,
    MAP,
    PIPELINE_INPUT_KEYS,
    PIPELINE_REGRESSIONS,
    REGRESSIONS,
    REPLAYED_KEYS,
    Regression,
    covers_in_order,
    recorded_poses,
    run_through_mcl,
    run_through_pipeline,
    sha256_file,
    status_runs,
    write_bev_config,
    write_node_config,
)

pytestmark = pytest.mark.integration

POSITION_TOL_M = 1e-3
ROTATION_TOL_DEG = 0.01
SEED_POSITION_TOL_M = 1e-5  # the same BEV through the same model: float32 equality


def by_key(reg: Regression, suffix: str) -> list[bytes]:
    return [m.payload for m in read_recording(reg.mcap) if m.key.endswith("/" + suffix)]


def config_changes(meta: dict) -> dict[str, tuple[object, object]]:
    """Filter config keys whose default differs from the one the recording was made with (a hint on failure)."""
    now, then = MclConfig().model_dump(mode="json"), meta["filter_config"]

    def flat(d: dict, pre: str = "") -> dict[str, object]:
        out: dict[str, object] = {}
        for k, v in d.items():
            out.update(flat(v, f"{pre}{k}.") if isinstance(v, dict) else {f"{pre}{k}": v})
        return out

    a, b = flat(then), flat(now)
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def test_the_committed_map_is_the_one_the_recordings_were_made_with() -> None:
    m = NdtMap.load(MAP)
    for reg in (*REGRESSIONS, *PIPELINE_REGRESSIONS):
        meta = json.loads(reg.sidecar.read_text())
        assert meta["map"]["sha256"] == sha256_file(MAP), f"{MAP} is not the map {reg.sidecar.name} names"
        assert meta["map"]["world_id"] == m.world_id
    assert MAP.stat().st_size < 1_500_000


@pytest.mark.parametrize("reg", PIPELINE_REGRESSIONS, ids=lambda r: r.name)
def test_the_committed_model_is_the_one_the_recording_was_made_with(reg: Regression) -> None:
    meta = json.loads(reg.sidecar.read_text())
    model = reg.mcap.parent / meta["model"]["file"]
    assert meta["model"]["sha256"] == sha256_file(model), f"{model} is not the model {reg.sidecar.name} names"
    assert load_checkpoint(model)[0]["world_id"] == NdtMap.load(MAP).world_id
    assert reg.mcap.stat().st_size + model.stat().st_size < 1_500_000


@pytest.mark.parametrize("reg", (*REGRESSIONS, *PIPELINE_REGRESSIONS), ids=lambda r: r.name)
def test_the_recording_covers_what_it_claims(reg: Regression) -> None:
    poses = recorded_poses(reg.mcap)
    n_scans = len(by_key(reg, topics.LIDAR_POINTS))
    assert len(poses) == n_scans > 10  # one pose per scan
    statuses = [p.status for p in poses]
    assert covers_in_order(statuses, reg.covers), f"{reg.mcap.name}: {status_runs(statuses)}, claims {reg.covers}"
    assert all((p.T_map_base is None) == (p.status == "initialising") for p in poses)


def test_the_kidnap_recording_is_seeded_kidnapped_and_relocalised() -> None:
    """The inputs are what the recording claims: seeds of the map's world on every scan's stamp but the first
    few, a jump of the scans (ground truth) with continuous odometry; and `localised` means near the truth."""
    meta = json.loads(KIDNAP.sidecar.read_text())
    scans = [PointCloud.decode(b) for b in by_key(KIDNAP, topics.LIDAR_POINTS)]
    stamps = [s.stamp_ns for s in scans]
    assert stamps == sorted(set(stamps))  # monotonic
    seeds = {s.source_stamp_ns: s for s in (PoseSeed.decode(b) for b in by_key(KIDNAP, topics.GP_SEED))}
    n0 = meta["inputs"]["seedless_scans"]
    assert sorted(seeds) == stamps[n0:] and n0 >= 1
    assert {s.world_id for s in seeds.values()} == {meta["map"]["world_id"]}
    gt = {m.stamp_ns: m.T_map_base.matrix() for m in (PoseStamped.decode(b) for b in by_key(KIDNAP, "ground_truth"))}
    odom = {m.stamp_ns: m.T_odom_base.matrix() for m in (Odometry.decode(b) for b in by_key(KIDNAP, topics.ODOM))}
    jump = meta["inputs"]["kidnap_after_scans"]
    gt_steps = [np.linalg.norm(gt[b][:3, 3] - gt[a][:3, 3]) for a, b in itertools.pairwise(stamps)]
    odom_steps = [np.linalg.norm(odom[b][:3, 3] - odom[a][:3, 3]) for a, b in itertools.pairwise(stamps)]
    assert gt_steps[jump - 1] > 10.0 and max(gt_steps[: jump - 1] + gt_steps[jump:]) < 1.0
    assert max(odom_steps) < 1.0  # nothing but the scans tells the filter
    poses = recorded_poses(KIDNAP.mcap)
    statuses = [p.status for p in poses]
    assert statuses[:n0] == ["initialising"] * n0
    assert "lost" not in statuses[:jump] and "lost" in statuses[jump:jump + 6], status_runs(statuses)
    lost = statuses.index("lost")
    relocalised = [i for i in range(lost, len(poses)) if statuses[i] == "localised"]
    assert relocalised
    for i, p in enumerate(poses):  # the kidnapped scans before `lost` are the detection delay
        if statuses[i] == "localised" and (i < jump or i >= relocalised[0]):
            assert p.T_map_base is not None
            err = np.linalg.norm(p.T_map_base.matrix()[:3, 3] - gt[p.source_stamp_ns][:3, 3])
            assert err < 0.75, f"scan {i}: localised {err:.2f} m from the truth"


@pytest.mark.parametrize("reg", (*REGRESSIONS, *PIPELINE_REGRESSIONS), ids=lambda r: r.name)
def test_replayed_recording_gives_the_recorded_poses(reg: Regression, tmp_path: Path) -> None:
    meta = json.loads(reg.sidecar.read_text())
    recorded = recorded_poses(reg.mcap)
    out = tmp_path / "again.mcap"
    run_through_mcl(["mcap", str(reg.mcap), "--topics", *REPLAYED_KEYS], out,
                    ["--map", str(MAP), *meta["mcl_args"]], ["hyloc/*/mcl/pose"],
                    write_node_config(tmp_path / "node.json"))
    again = {p.source_stamp_ns: p for p in recorded_poses(out)}
    assert sorted(again) == sorted(p.source_stamp_ns for p in recorded)
    hint = f" (filter defaults changed since the recording: {config_changes(meta)})"
    got, want = [again[p.source_stamp_ns].status for p in recorded], [p.status for p in recorded]
    if got != want:
        i = next(i for i, (g, w) in enumerate(zip(got, want, strict=True)) if g != w)
        pytest.fail(f"scan {i}: status {got[i]}, recorded {want[i]}; runs {status_runs(got)}, recorded "
                    f"{status_runs(want)}{hint}")
    for i, p in enumerate(recorded):
        q = again[p.source_stamp_ns]
        assert (p.T_map_base is None) == (q.T_map_base is None)
        assert q.n_particles == p.n_particles, f"scan {i}: {q.n_particles} particles, recorded {p.n_particles}{hint}"
        if p.T_map_base is not None and q.T_map_base is not None:
            a, b = p.T_map_base.matrix(), q.T_map_base.matrix()
            dp = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
            dr = float(np.degrees(rotation_angle(a[:3, :3], b[:3, :3])))
            assert dp < POSITION_TOL_M and dr < ROTATION_TOL_DEG, f"scan {i} ({p.status}): {dp:.2e} m, {dr:.2e}°{hint}"


@pytest.mark.parametrize("reg", PIPELINE_REGRESSIONS, ids=lambda r: r.name)
def test_the_system1_recording_is_kidnapped_and_relocalised(reg: Regression) -> None:
    """Its seeds are System 1's own (one per scan, the model's world); the scans jump (ground truth) while
    odometry stays continuous; `lost` follows the jump and `localised` means near the truth."""
    meta = json.loads(reg.sidecar.read_text())
    stamps = [PointCloud.decode(b).stamp_ns for b in by_key(reg, topics.LIDAR_POINTS)]
    assert stamps == sorted(set(stamps))
    seeds = [PoseSeed.decode(b) for b in by_key(reg, topics.GP_SEED)]
    assert [s.source_stamp_ns for s in seeds] == stamps and {s.world_id for s in seeds} == {meta["model"]["world_id"]}
    assert [BevImage.decode(b).source_stamp_ns for b in by_key(reg, topics.BEV)] == stamps
    gt = {m.stamp_ns: m.T_map_base.matrix() for m in (PoseStamped.decode(b) for b in by_key(reg, "ground_truth"))}
    odom = {m.stamp_ns: m.T_odom_base.matrix() for m in (Odometry.decode(b) for b in by_key(reg, topics.ODOM))}
    jump = meta["inputs"]["kidnap_after_scans"]
    gt_steps = [np.linalg.norm(gt[b][:3, 3] - gt[a][:3, 3]) for a, b in itertools.pairwise(stamps)]
    odom_steps = [np.linalg.norm(odom[b][:3, 3] - odom[a][:3, 3]) for a, b in itertools.pairwise(stamps)]
    assert gt_steps[jump - 1] > 10.0 and max(gt_steps[: jump - 1] + gt_steps[jump:]) < 1.0
    assert max(odom_steps) < 1.0
    assert_kidnapped_and_relocalised(recorded_poses(reg.mcap), gt, jump)


def assert_kidnapped_and_relocalised(poses: list[PoseEstimate], gt: dict[int, np.ndarray], jump: int) -> None:
    """`lost` within 6 scans of the jump and never before it; every `localised` pose within 0.75 m of the truth
    (but for the kidnapped scans before `lost`: the detection delay); `localised` again after `lost`."""
    statuses = [p.status for p in poses]
    assert "lost" not in statuses[:jump] and "lost" in statuses[jump:jump + 6], status_runs(statuses)
    lost = statuses.index("lost")
    assert "localised" in statuses[lost:], status_runs(statuses)
    for i, p in enumerate(poses):
        if statuses[i] == "localised" and not jump <= i < lost:
            assert p.T_map_base is not None
            err = np.linalg.norm(p.T_map_base.matrix()[:3, 3] - gt[p.source_stamp_ns][:3, 3])
            assert err < 0.75, f"scan {i}: localised {err:.2f} m from the truth"


@pytest.mark.parametrize("reg", PIPELINE_REGRESSIONS, ids=lambda r: r.name)
def test_system1_in_the_loop_gives_the_recorded_bevs_and_seeds_and_relocalises(reg: Regression, tmp_path: Path
                                                                                ) -> None:
    meta = json.loads(reg.sidecar.read_text())
    out = tmp_path / "again.mcap"
    run_through_pipeline(["mcap", str(reg.mcap), "--topics", *PIPELINE_INPUT_KEYS], out,
                         ["--map", str(MAP), *meta["mcl_args"]], ["hyloc/*/bev", "hyloc/*/gp/seed", "hyloc/*/mcl/pose"],
                         write_node_config(tmp_path / "node.json"),
                         write_bev_config(tmp_path / "bev.json", meta["model"]["bev_config"]),
                         reg.mcap.parent / meta["model"]["file"])
    again = [m for m in read_recording(out)]
    bevs = {b.source_stamp_ns: b for b in (BevImage.decode(m.payload) for m in again if m.key.endswith("/bev"))}
    for bev in (BevImage.decode(x) for x in by_key(reg, topics.BEV)):
        assert np.array_equal(bevs[bev.source_stamp_ns].image, bev.image), f"BEV of scan {bev.source_stamp_ns}"
    seeds = {s.source_stamp_ns: s for s in (PoseSeed.decode(m.payload) for m in again if m.key.endswith("/gp/seed"))}
    recorded_seeds = [PoseSeed.decode(x) for x in by_key(reg, topics.GP_SEED)]
    assert sorted(seeds) == [s.source_stamp_ns for s in recorded_seeds]
    for i, s in enumerate(recorded_seeds):
        r = seeds[s.source_stamp_ns]
        np.testing.assert_allclose(r.position, s.position, rtol=0, atol=SEED_POSITION_TOL_M, err_msg=f"seed {i}")
        np.testing.assert_allclose(r.position_cov, s.position_cov, rtol=1e-5, atol=1e-9, err_msg=f"seed {i}")
        np.testing.assert_allclose(r.quaternion, s.quaternion, rtol=0, atol=1e-6, err_msg=f"seed {i}")
        np.testing.assert_array_equal(r.orientation_cov, s.orientation_cov, err_msg=f"seed {i}")
    poses = {p.source_stamp_ns: p for p in (PoseEstimate.decode(m.payload) for m in again
                                             if m.key.endswith("/mcl/pose"))}
    recorded = recorded_poses(reg.mcap)
    assert sorted(poses) == [p.source_stamp_ns for p in recorded]
    run = [poses[p.source_stamp_ns] for p in recorded]
    assert covers_in_order([p.status for p in run], reg.covers), status_runs([p.status for p in run])
    gt = {m.stamp_ns: m.T_map_base.matrix() for m in (PoseStamped.decode(b) for b in by_key(reg, "ground_truth"))}
    assert_kidnapped_and_relocalised(run, gt, meta["inputs"]["kidnap_after_scans"])
