"""The NDT map: its build (services.map.core), file format and typed build config (common.ndt_map),
refusals, the CLI (services.map.__main__)."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.errors import MapError
from common.geometry import euler_to_matrix, make_transform
from common.ndt_cells import points_to_cells
from common.ndt_map import NdtMap, NdtMapConfig
from common.splits import load_split, world_id
from services.map.__main__ import main as map_main
from services.map.core import NdtMapBuilder
from tests.mcl_fixtures import TinySim, make_tiny_sim, sim_available

Arrays = dict[str, np.ndarray]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    if not sim_available():
        pytest.skip("services.sim is not installed")
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


def _scans(n: int, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    scans, poses = [], []
    for k in range(n):
        pts = rng.normal(size=(3000, 3)) * [10, 10, 1.5]
        scans.append(pts.astype(np.float32))
        poses.append(make_transform(euler_to_matrix(0.0, 0.02 * k, 0.3 * k), np.array([2.0 * k, -k, 0.1 * k])))
    return scans, np.array(poses)


def small_map(resolutions: tuple[float, ...] = (1.0, 2.0)) -> NdtMap:
    scans, poses = _scans(6)
    b = NdtMapBuilder(NdtMapConfig(resolutions=list(resolutions), min_range=0.0, min_travel_m=0.0))
    for s, T in zip(scans, poses, strict=True):
        b.add_scan(s, T)
    b.add_explored(poses[:, :3, 3])
    return b.finish("test:0000")


def test_incremental_build_equals_one_batch_of_all_points() -> None:
    scans, poses = _scans(6)
    cfg = NdtMapConfig(resolutions=[1.0], min_range=0.0, max_range=1e9, min_travel_m=0.0)
    b = NdtMapBuilder(cfg)
    for s, T in zip(scans, poses, strict=True):
        b.add_scan(s, T)
    m = b.finish("w")
    allpts = np.concatenate([s.astype(np.float64) @ T[:3, :3].T + T[:3, 3] for s, T in zip(scans, poses, strict=True)])
    ref = points_to_cells(allpts, 1.0, min_points=cfg.min_points, eig_ratio=cfg.eig_ratio, eig_floor=cfg.eig_floor)
    assert len(m.fine) == len(ref) > 500
    order = np.lexsort(m.fine.ijk.T)
    ref_order = np.lexsort(ref.ijk.T)
    np.testing.assert_array_equal(m.fine.ijk[order], ref.ijk[ref_order])
    np.testing.assert_array_equal(m.fine.counts[order], ref.counts[ref_order])
    np.testing.assert_allclose(m.fine.means[order], ref.means[ref_order], atol=1e-6)
    np.testing.assert_allclose(m.fine.covs[order], ref.covs[ref_order], atol=1e-6)


def test_builder_grows_past_initial_capacity_and_respects_max_cells() -> None:
    rng = np.random.default_rng(5)
    pts = rng.uniform(-60, 60, size=(200000, 3))
    b = NdtMapBuilder(NdtMapConfig(resolutions=[0.5], min_range=0.0, max_range=1e9, min_points=3))
    b.add_scan(pts, np.eye(4))
    assert b.levels[0].m > 1 << 16  # the initial table held 65536 voxels
    b2 = NdtMapBuilder(NdtMapConfig(resolutions=[0.5], min_range=0.0, max_range=1e9, max_cells=100000))
    with pytest.raises(MapError, match="max_cells=100000"):
        b2.add_scan(pts, np.eye(4))


def test_min_travel_skips_standstill_and_empty_build_is_an_error() -> None:
    b = NdtMapBuilder(NdtMapConfig(min_travel_m=0.5))
    assert b.wants(np.eye(4))
    b.add_scan(np.zeros((10, 3), np.float32) + 5, np.eye(4))
    assert not b.wants(make_transform(np.eye(3), np.array([0.3, 0.0, 0.0])))
    assert b.wants(make_transform(np.eye(3), np.array([0.6, 0.0, 0.0])))
    with pytest.raises(MapError, match="no scan"):
        NdtMapBuilder(NdtMapConfig()).finish("w")


def test_save_load_roundtrip_and_grid_lookup(tmp_path: Path) -> None:
    m = small_map()
    p = m.save(tmp_path / "m.npz")
    assert not (tmp_path / "m.npz.tmp").exists()
    m2 = NdtMap.load(p, expected_world_id="test:0000")
    assert m2.world_id == "test:0000" and len(m2.levels) == 2
    assert m2.build_config["map"]["resolutions"] == [1.0, 2.0]
    for a, b in zip(m.levels, m2.levels, strict=True):
        np.testing.assert_array_equal(a.ijk, b.ijk)
        np.testing.assert_array_equal(a.means, b.means)
        np.testing.assert_array_equal(a.covs, b.covs)
    np.testing.assert_array_equal(m2.explored_positions, m.explored_positions)
    lv = m2.fine
    np.testing.assert_array_equal(lv.index.lookup(lv.ijk.astype(np.int64)), np.arange(len(lv)))
    far = lv.ijk.astype(np.int64).max(axis=0) + 5
    assert lv.index.lookup(far[None])[0] == -1


def test_content_digest_ignores_the_build_time_and_sees_every_array_and_the_world(tmp_path: Path) -> None:
    m = small_map()
    a = NdtMap.load(m.save(tmp_path / "a.npz"))
    elsewhere = {**m.build_config, "data": "/another/folder"}
    later = NdtMap(m.levels, m.explored_positions, m.world_id, elsewhere, "2030-01-01T00:00:00+00:00")
    b = NdtMap.load(later.save(tmp_path / "b.npz"))
    assert (tmp_path / "a.npz").read_bytes() != (tmp_path / "b.npz").read_bytes()
    assert a.content_sha256() == b.content_sha256() == m.content_sha256()
    moved = m.explored_positions.copy()
    moved[0, 0] += 1e-9
    assert NdtMap(m.levels, moved, m.world_id, m.build_config).content_sha256() != m.content_sha256()
    assert NdtMap(m.levels, m.explored_positions, "test:0001", m.build_config).content_sha256() != m.content_sha256()
    assert small_map((1.0,)).content_sha256() != m.content_sha256()
    other_config = {**m.build_config, "map": {**m.build_config["map"], "min_points": 7}}
    assert NdtMap(m.levels, m.explored_positions, m.world_id, other_config).content_sha256() != m.content_sha256()


def _rewrite(src: Path, dst: Path, edit: Callable[[Arrays], None]) -> None:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    with open(dst, "wb") as f:
        np.savez(f, **arrays)


def test_load_refuses_wrong_or_corrupt_files(tmp_path: Path) -> None:
    p = small_map().save(tmp_path / "m.npz")
    with pytest.raises(MapError, match="not found"):
        NdtMap.load(tmp_path / "missing.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(MapError, match="not an NDT map"):
        NdtMap.load(tmp_path / "text.npz")
    raw = p.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(MapError, match=r"trunc\.npz"):
        NdtMap.load(tmp_path / "trunc.npz")
    with pytest.raises(MapError, match="expected world 'other:1'"):
        NdtMap.load(p, expected_world_id="other:1")

    def corrupt(a: Arrays) -> None:
        a["L0_means"] = a["L0_means"].copy()
        a["L0_means"][3, 1] += 1e-3
    _rewrite(p, tmp_path / "bad.npz", corrupt)
    with pytest.raises(MapError, match="'L0_means' is corrupt: SHA-256"):
        NdtMap.load(tmp_path / "bad.npz")

    def version(a: Arrays) -> None:
        h = json.loads(bytes(a["header"]).decode())
        h["version"] = 99
        a["header"] = np.frombuffer(json.dumps(h).encode(), np.uint8)
    _rewrite(p, tmp_path / "v99.npz", version)
    with pytest.raises(MapError, match="expected hyloc-ndt-map version 1, found version 99"):
        NdtMap.load(tmp_path / "v99.npz")

    def drop(a: Arrays) -> None:
        del a["L1_covs"]
    _rewrite(p, tmp_path / "drop.npz", drop)
    with pytest.raises(MapError, match="'L1_covs' listed in the header is missing"):
        NdtMap.load(tmp_path / "drop.npz")
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as z:
        z.writestr("header.npy", b"garbage")
    with pytest.raises(MapError, match=r"other\.npz"):
        NdtMap.load(tmp_path / "other.npz")


def test_map_config_is_the_typed_build_config_and_refuses_missing_or_bad_fields(tmp_path: Path) -> None:
    m = small_map()
    want = NdtMapConfig(resolutions=[1.0, 2.0], min_range=0.0, min_travel_m=0.0)
    assert m.map_config == want
    p = m.save(tmp_path / "m.npz")
    assert NdtMap.load(p).map_config == want

    def header(edit: Callable[[dict[str, Any]], object]) -> Callable[[Arrays], None]:
        def f(a: Arrays) -> None:
            h = json.loads(bytes(a["header"]).decode())
            edit(h["build_config"])
            a["header"] = np.frombuffer(json.dumps(h).encode(), np.uint8)
        return f

    _rewrite(p, tmp_path / "nomap.npz", header(lambda bc: bc.pop("map")))
    nomap = NdtMap.load(tmp_path / "nomap.npz")  # the file is intact: only the typed view refuses
    with pytest.raises(MapError, match=r"nomap\.npz: build_config\['map'\]: expected the NdtMapConfig"):
        _ = nomap.map_config
    _rewrite(p, tmp_path / "missing.npz", header(lambda bc: bc["map"].pop("eig_ratio")))
    with pytest.raises(MapError, match=r"missing\.npz: build_config\['map'\] lacks field\(s\) eig_ratio"):
        _ = NdtMap.load(tmp_path / "missing.npz").map_config
    _rewrite(p, tmp_path / "bad.npz", header(lambda bc: bc["map"].update(eig_ratio=-1.0)))
    with pytest.raises(MapError, match=r"bad\.npz: .*not a valid NdtMapConfig: eig_ratio: .*found -1\.0"):
        _ = NdtMap.load(tmp_path / "bad.npz").map_config
    _rewrite(p, tmp_path / "extra.npz", header(lambda bc: bc["map"].update(colour="red")))
    with pytest.raises(MapError, match=r"extra\.npz: .*colour: Extra inputs are not permitted"):
        _ = NdtMap.load(tmp_path / "extra.npz").map_config


def test_map_build_cli_on_tiny_sim(tiny: TinySim, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = NdtMap.load(tiny.map_path)
    split = load_split(tiny.split)
    assert m.world_id == world_id(tiny.root, split)
    assert len(m.fine) > 2000 and m.fine.resolution == 1.0
    assert m.build_config["split"]["train"] == list(split.train)
    assert sum(s["scans"] for s in m.build_config["sessions"].values()) == len(m.explored_positions)
    assert tiny.map_path.with_suffix(".png").stat().st_size > 10000
    # every training scan position lies inside the mapped area, on the ground cells' level
    lo, hi = m.fine.bounds()
    assert np.all((m.explored_positions >= lo) & (m.explored_positions <= hi))
    assert map_main(["info", str(tiny.map_path)]) == 0
    assert json.loads(capsys.readouterr().out)["world_id"] == m.world_id
    assert map_main(["build", "--dump-config", "--resolution", "0.5", "2"]) == 0
    dumped = json.loads(capsys.readouterr().out)  # every flag, the map's own config nested under "map"
    assert dumped["map"]["resolutions"] == [0.5, 2.0] and dumped["progress"] is True and dumped["png"] is True
    rc = map_main(["build", "--data", str(tmp_path / "nowhere"), "--split", str(tiny.split), "-o",
                   str(tmp_path / "x.npz"), "--no-progress"])
    assert rc == 1 and "hyloc: error:" in capsys.readouterr().err
    assert map_main(["info", str(tmp_path / "x.npz")]) == 1
