"""The container yard (`hyloc sim --preset yard|yard_tiny`): repeated structure that really repeats,
containers that really move between sessions, routes along and across the rows in both directions,
and NCLT files that read back (the same bytes for the same seed)."""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common.geometry import F_NED_TO_REP103
from common.nclt import NcltSession, available_dates
from common.splits import paper_split
from services.sim.__main__ import main
from services.sim.config import config_for
from services.sim.core import SessionPlan, build, iter_scans, plan_sessions, session_scene
from services.sim.meshes import Kind, Mesh
from services.sim.sessions import all_specs
from services.sim.world import World
from services.sim.worlds import generate_world

TWO = ["2012-02-04", "2012-10-28"]
SPECS = {s.date: s for s in all_specs()}


@pytest.fixture(scope="module")
def yard() -> World:
    cfg = config_for("yard")
    return generate_world(cfg.world, cfg.seed)


@pytest.fixture(scope="module")
def yard_plans(yard: World) -> dict[str, SessionPlan]:
    return plan_sessions(yard, config_for("yard"))


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("yard_tiny")
    assert main(["--preset", "yard_tiny", "--out", str(root), "--seed", "2", "--no-progress"]) == 0
    return root


def _digest(root: Path, dates: list[str]) -> dict[str, str]:
    out = {}
    for d in dates:
        files = sorted((root / d).rglob("*")) + [root / "ground_truth" / f"groundtruth_{d}.csv",
                                                  root / "ground_truth_cov" / f"cov_{d}.csv"]
        out.update({str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest() for f in files
                    if f.is_file()})
    return out


def _container_boxes(mesh: Mesh) -> np.ndarray:
    """(n, 7) per container box of a mesh: centre x, y, z0, length, width, height, yaw (boxes() writes
    8 vertices per box: x fastest, then y, then z)."""
    tri = mesh.triangles[mesh.kind == Kind.CONTAINER]
    if len(tri) == 0:
        return np.zeros((0, 7))
    first = np.unique(tri.min(axis=1) // 8 * 8)
    v = mesh.vertices[first[:, None] + np.arange(8)[None]].astype(np.float64)  # (n, 8, 3)
    along, across, up = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], v[:, 4] - v[:, 0]
    centre = v[:, :4, :2].mean(axis=1)
    return np.c_[centre, v[:, 0, 2], np.linalg.norm(along, axis=1), np.linalg.norm(across, axis=1),
                 up[:, 2], np.arctan2(along[:, 1], along[:, 0])]


def test_containers_are_identical_boxes_on_a_regular_grid(yard: World) -> None:
    st = yard.containers
    assert st is not None and len(st.xy) >= 800 and int(st.base.sum()) >= 1500
    boxes = _container_boxes(yard.session_mesh(SPECS["2012-01-08"], np.random.default_rng(0)))
    assert len(boxes) >= 1500
    # Two length classes only (40 ft, 20 ft), one width, one height: most boxes are the same box.
    dims = Counter(map(tuple, np.round(boxes[:, 3:6], 3).tolist()))
    assert len(dims) == 2 and dims.most_common(1)[0][1] >= 0.5 * len(boxes)
    assert {round(d[1], 3) for d in dims} == {2.44} and {round(d[2], 3) for d in dims} == {2.59}
    assert np.all(np.abs(boxes[:, 6]) < 0.011)  # all along the rows (set down within 0.6 degrees)
    # The grid: every block has the same rows (slot y modulo the aisle spacing takes 5 values yard-wide),
    # and the 40 ft (20 ft) slots the same 5 (10) bays in every column of blocks.
    yc = yard.config.yard
    assert yc is not None
    xs, ys = (np.unique(yard.network.nodes[:, k]) for k in (0, 1))
    assert np.ptp(np.diff(xs)) < 1e-9 and np.ptp(np.diff(ys)) < 1e-9  # regular aisles: one x, one y per line
    y_mod = np.round(np.mod(st.xy[:, 1] - ys[0], ys[1] - ys[0]), 3)
    n_blocks = int(st.block.max()) + 1
    assert n_blocks >= 25 and len(np.unique(y_mod)) == 5
    for length, bays in zip(yc.container_lengths_m, (5, 10), strict=True):
        cls = st.length == length
        x_mod = np.round(np.mod(st.xy[cls, 0] - xs[0], xs[1] - xs[0]), 3)
        assert len(np.unique(x_mod)) == bays and len(np.unique(st.block[cls])) >= 5
    # Identical masts at the same corner of every aisle crossing.
    nodes = yard.network.nodes
    assert len(yard.poles_xy) == len(nodes)
    off = yard.poles_xy - nodes[np.argmin(np.linalg.norm(yard.poles_xy[:, None] - nodes[None], axis=2), axis=1)]
    assert np.ptp(off, axis=0).max() < 1e-9
    # Buildings only beyond the perimeter fence.
    fence = np.array([np.r_[a, b] for a, b, k in yard.walls if k == Kind.FENCE]).reshape(-1, 2, 2)
    lo, hi = fence.reshape(-1, 2).min(axis=0), fence.reshape(-1, 2).max(axis=0)
    centres = np.array([c for c, *_ in yard.buildings])
    assert len(centres) >= 5
    inside = np.all((centres > lo) & (centres < hi), axis=1)
    assert not np.any(inside)


def test_containers_move_between_sessions_and_the_rest_stays(yard: World) -> None:
    cfg = config_for("yard")
    a, b = SPECS["2012-01-08"], SPECS["2012-08-20"]
    scene_a, scene_b = session_scene(yard, cfg, a), session_scene(yard, cfg, b)
    box_a, box_b = _container_boxes(scene_a.mesh), _container_boxes(scene_b.mesh)
    key_a = {tuple(r) for r in np.round(box_a[:, :3], 2).tolist()}
    key_b = {tuple(r) for r in np.round(box_b[:, :3], 2).tolist()}
    gone, new = key_a - key_b, key_b - key_a
    # Some container stands in one session's scene and not in the other's, both ways; most stay put.
    assert len(gone) >= 20 and len(new) >= 20
    assert len(key_a & key_b) > 0.75 * max(len(key_a), len(key_b))
    st = yard.containers
    assert st is not None
    ta, _ = st.session_state(a.date_key)
    tb, _ = st.session_state(b.date_key)
    changed = np.count_nonzero(ta != tb)
    assert 0.05 * len(ta) < changed < 0.4 * len(ta)
    assert np.all((ta >= 0) & (ta <= st.max_tiers)) and np.all((tb >= 0) & (tb <= st.max_tiers))
    # Deterministic by world seed and date alone: the same date again (and another car stream) gives the
    # same containers; the static backbone has none.
    again = yard.session_mesh(a, np.random.default_rng(12345))
    assert np.array_equal(_container_boxes(again), box_a)
    assert not np.any(yard.static_mesh.kind == Kind.CONTAINER)
    other = generate_world(cfg.world, cfg.seed + 1).containers
    assert other is not None and not np.array_equal(other.session_state(a.date_key)[0][:100], ta[:100])


def test_routes_drive_along_and_across_the_rows_in_both_directions(yard: World,
                                                                    yard_plans: dict[str, SessionPlan]) -> None:
    net = yard.network
    a, b = net.nodes[net.edges[:, 0]], net.nodes[net.edges[:, 1]]
    along_rows = np.abs(b[:, 0] - a[:, 0]) > np.abs(b[:, 1] - a[:, 1])
    axis = np.where(along_rows, 0, 1)
    edge_sign = np.sign((b - a)[np.arange(len(a)), axis])
    ways: dict[str, dict[int, set[int]]] = {"train": {}, "test": {}}
    for plan in yard_plans.values():
        tr = plan.trajectory
        xy = tr.T_map_base[:, :2, 3]
        v = np.gradient(xy, tr.t_s, axis=0)
        on = tr.edge
        ok = (on >= 0) & (tr.speed > 0.3)
        sign = np.sign(v[np.flatnonzero(ok), axis[on[ok]]]) * edge_sign[on[ok]]
        for edge, s in set(zip(on[ok].tolist(), sign.astype(int).tolist(), strict=True)):
            ways[plan.spec.role].setdefault(edge, set()).add(s)
    overall: dict[int, set[int]] = {}
    for role in ("train", "test"):
        for e, s in ways[role].items():
            overall.setdefault(e, set()).update(s)
        assert sum(1 for e in ways[role] if along_rows[e]) >= 8  # along many rows
        assert sum(1 for e in ways[role] if not along_rows[e]) >= 8  # and across them, between blocks
    # Rows revisited both ways, in several aisles; training itself drives some both ways, and test
    # sessions drive rows the way no training session did (the map saw those blocks from the other side).
    rows_both = [e for e, s in overall.items() if along_rows[e] and s == {-1, 1}]
    assert len(rows_both) >= 4 and len({float(a[e, 1]) for e in rows_both}) >= 3
    assert sum(1 for e, s in ways["train"].items() if along_rows[e] and s == {-1, 1}) >= 2
    reversed_in_test = [e for e, s in ways["test"].items() if along_rows[e] and s - ways["train"].get(e, set())]
    assert len(reversed_in_test) >= 2
    # Every session drives a few hundred scans, on the aisles (never through a block).
    st = yard.containers
    assert st is not None
    for plan in yard_plans.values():
        assert 600 <= plan.n_scans <= 800
        xy = plan.trajectory.T_map_base[:, :2, 3]
        d = np.abs(xy[:, None, :] - st.xy[None, ::7])
        inside = (d[..., 0] < st.length[None, ::7] / 2) & (d[..., 1] < st.width / 2)
        assert not np.any(inside)


def test_same_seed_same_bytes_and_the_files_read_back(tiny_root: Path, tmp_path: Path) -> None:
    assert main(["--preset", "yard_tiny", "--out", str(tmp_path), "--seed", "2", "--no-progress",
                 "--sessions", *TWO]) == 0
    a, b = _digest(tiny_root, TWO), _digest(tmp_path, TWO)
    assert len(a) > 40 and a == b
    dates = available_dates(tiny_root)
    split = paper_split()
    assert dates == sorted([*split.train, *split.test])
    m = json.loads((tiny_root / "sim_world.json").read_text())
    assert m["preset"] == "yard_tiny" and m["split"]["train"] == sorted(split.train)
    assert m["world"]["containers"]["slots"] > 20 and m["world"]["trees"] == 0
    assert (tiny_root / "sim_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cfg = config_for("yard_tiny", seed=2)
    world, plans = build(cfg)
    for date in TWO:
        plan = plans[date]
        s = NcltSession.open(tiny_root, date)
        assert len(s) == plan.n_scans and sum(s.skipped.values()) == 0
        assert np.array_equal(s.stamps_ns, plan.scan_utime * 1000)
        assert np.allclose(s.T_map_base, plan.T_map_base_scans, atol=1e-9)
        assert np.allclose(s.T_odom_base, plan.T_odom_base_scans, atol=1e-9)
        assert np.allclose(s.ground_truth.T, plan.trajectory.T_map_base, atol=1e-9)
        scene = session_scene(world, cfg, plan.spec)
        on_boxes = 0
        for (utime, scan), k in zip(iter_scans(scene, plan, cfg, start=2, stop=5), range(2, 5), strict=True):
            got = s.scan(k)
            assert got.utime == utime
            assert np.max(np.abs(got.points_base - scan.points_body_ned @ F_NED_TO_REP103.T)) <= 0.0025 + 1e-5
            assert np.array_equal(got.intensity, scan.intensity)
            on_boxes += int(np.count_nonzero(scan.kind == Kind.CONTAINER))
        assert on_boxes > 300  # the scans see the container blocks


def test_cli_lists_the_yard_and_its_config_round_trips(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ex:
        main(["--help"])
    assert ex.value.code == 0
    text = capsys.readouterr().out
    assert "yard_tiny" in text and "yard (~250 x 250 m" in text
    assert main(["--preset", "yard", "--out", str(tmp_path / "y"), "--dump-config"]) == 0
    dumped = capsys.readouterr().out
    doc = json.loads(dumped)
    assert doc["world"]["yard"]["row_aisle_spacing_m"] == 21.0 and doc["route"]["cruise_speed_mps"] == 2.0
    f = tmp_path / "yard.json"
    f.write_text(dumped)
    assert main(["--config", str(f), "--dump-config"]) == 0
    assert json.loads(capsys.readouterr().out) == doc
    assert main(["--preset", "small", "--dump-config"]) == 0
    assert "yard" not in json.loads(capsys.readouterr().out)["world"]  # a campus's dump keeps its bytes
