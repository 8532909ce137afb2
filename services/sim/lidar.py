"""The Velodyne HDL-32E as mounted on the NCLT Segway, ray-cast with open3d (Embree).

Sensor model (NCLT_FORMAT.md):
- 32 lasers from -30.67° to +10.67° in 41.34°/31 steps; the laser id byte is the hardware id,
  whose elevations interleave (id 0: -30.67°, id 1: -9.33°, id 2: -29.33°, ..., id 31: +10.67°),
  so ring (bottom-to-top) = id / 2 for even ids and 16 + (id - 1) / 2 for odd ids.
- One revolution per scan at a configurable azimuth step with a random phase per scan; every
  ray of a scan is cast from the scan's pose (no motion distortion: velodyne_sync is
  motion-compensated anyway).
- Sensor frame z down like NCLT's body frame; mounted at x_body_sensor = (0.002, -0.004, -0.957 m,
  roll 0.807°, pitch 0.166°, heading -90.703°): ~0.96 m above the body origin, yawed -90°.
- Semi-transparent surfaces (crowns, mesh fences) let a ray through with probability
  1 - opacity; it is cast on from just behind the hit, up to `MAX_PASSES` times.
- Each first hit then goes through the sensor model (services/sim/sensor_model.py): range noise,
  loss (random, grazing, range; dark surfaces fade sooner), depth inside crowns, intensity by
  surface and incidence. Misses (sky), returns beyond max range, nearer than min range, below
  the terrain, or outside the fixed-point range -100 ... +227.675 m are dropped. Far returns
  (beyond +63.8 m, where an int16 reader wraps) are kept.
Points come out in the NCLT body frame (x forward, y right, z down), in firing order
(azimuth-major, laser id within a firing).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from common.geometry import F_NED_TO_REP103, make_transform, xyzrph_to_matrix
from services.sim.config import LidarConfig
from services.sim.meshes import Mesh
from services.sim.sensor_model import RayHits, SceneArrays, sensor_model
from services.sim.world import Grid, Terrain

F64 = NDArray[np.float64]
SensorModel = Callable[[RayHits, SceneArrays, LidarConfig, F64],
                       tuple[NDArray[np.bool_], F64, NDArray[np.uint8], NDArray[np.uint8]]]

N_LASERS = 32
ELEVATION_MIN_DEG = -30.67
ELEVATION_STEP_DEG = 41.34 / 31.0
#: ring (0 = lowest) of each hardware laser id.
RING_OF_LASER = np.array([i // 2 if i % 2 == 0 else 16 + (i - 1) // 2 for i in range(N_LASERS)])
#: elevation (degrees, up positive) of each hardware laser id.
LASER_ELEVATION_DEG = ELEVATION_MIN_DEG + ELEVATION_STEP_DEG * RING_OF_LASER
#: NCLT extrinsic of the HDL-32E: x, y, z (m), roll, pitch, heading (deg), body (z down) <- sensor.
X_BODY_SENSOR = (0.002, -0.004, -0.957, 0.807, 0.166, -90.703)
T_BODY_SENSOR = xyzrph_to_matrix(np.r_[X_BODY_SENSOR[:3], np.deg2rad(X_BODY_SENSOR[3:])])
#: base_link (REP-103) <- NCLT body (z down): the axis flip F.
T_BASE_BODY = make_transform(F_NED_TO_REP103, np.zeros(3))
T_BASE_SENSOR = T_BASE_BODY @ T_BODY_SENSOR
MAX_PASSES = 3
#: how far past a semi-transparent hit a passing ray restarts (m).
PASS_EPS = 0.03


@dataclass(frozen=True)
class RayPattern:
    """One revolution: K = n_azimuth x 32 rays in firing order.

    dirs_sensor (K, 3) unit vectors in the sensor frame (z down: an upward laser has z < 0),
    laser_id (K,) uint8 hardware ids, azimuth_step (rad)."""

    dirs_sensor: F64
    laser_id: NDArray[np.uint8]
    azimuth_step: float

    @property
    def n_rays(self) -> int:
        return len(self.laser_id)


def ray_pattern(azimuth_step_deg: float) -> RayPattern:
    n_az = round(360.0 / azimuth_step_deg)
    az = np.arange(n_az) * (2 * np.pi / n_az)
    el = np.deg2rad(LASER_ELEVATION_DEG)
    a = np.repeat(az, N_LASERS)
    e = np.tile(el, n_az)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)], axis=1)
    ids = np.tile(np.arange(N_LASERS, dtype=np.uint8), n_az)
    return RayPattern(d, ids, 2 * np.pi / n_az)


def _tensor(a: NDArray[np.generic]) -> o3d.core.Tensor:
    """A copy of `a` as an open3d CPU tensor of the same dtype."""
    # open3d's stubs mark dtype and device required; both default (from the array, CPU:0) at run time.
    return o3d.core.Tensor(a)  # type: ignore[call-overload]


def _rz(phase: F64) -> F64:
    c, s = np.cos(phase), np.sin(phase)
    R = np.zeros((len(phase), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


@dataclass
class LidarScan:
    """One simulated velodyne_sync scan: points_body_ned (N, 3) float64 metres (NCLT body frame),
    intensity (N,) uint8, laser_id (N,) uint8; `kind` (N,) uint8 surface kinds (for tests/pictures,
    not written)."""

    points_body_ned: F64
    intensity: NDArray[np.uint8]
    laser_id: NDArray[np.uint8]
    kind: NDArray[np.uint8]


class SimScene:
    """A merged triangle mesh in an open3d RaycastingScene, with its surface attributes, the
    terrain (for the below-ground check) and the ground's reflectivity raster."""

    def __init__(self, mesh: Mesh, terrain: Terrain | None = None, ground_grid: Grid | None = None,
                 ground_reflect: NDArray[np.uint8] | None = None):
        if mesh.n_triangles == 0:
            raise ValueError("SimScene: the mesh has no triangles")
        self.mesh = mesh
        self.terrain = terrain
        self.ground_grid = ground_grid
        self.ground_reflect = ground_reflect
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(_tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                                  _tensor(np.ascontiguousarray(mesh.triangles, np.uint32)))
        self.rays_cast = 0
        empty_u8 = np.zeros((0, 0), np.uint8)
        self.arrays = SceneArrays(
            kind=mesh.kind, reflect=mesh.reflect,
            ground_reflect=ground_reflect if ground_reflect is not None and ground_grid is not None else empty_u8,
            ground_origin=(ground_grid.x0, ground_grid.y0, ground_grid.res) if ground_grid else (0.0, 0.0, 1.0),
            terrain_heights=terrain.heights if terrain is not None else np.zeros((0, 0)),
            terrain_origin=(terrain.x0, terrain.y0, terrain.res) if terrain is not None else (0.0, 0.0, 1.0))

    def cast(self, origins: NDArray[np.float32], dirs: NDArray[np.float32]
             ) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.float32]]:
        """First hits of rays (R, 3) + (R, 3) unit: t (R,) (inf: miss), triangle (R,) (-1: miss),
        triangle normal (R, 3)."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32, copy=False)
        ans = self._scene.cast_rays(_tensor(rays))
        self.rays_cast += len(rays)
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        return t, prim, ans["primitive_normals"].numpy()


def simulate_scans(scene: SimScene, T_map_base: F64, pattern: RayPattern, cfg: LidarConfig,
                   rngs: list[np.random.Generator], model: SensorModel = sensor_model) -> list[LidarScan]:
    """Ray-cast B scans at once from poses T_map_base (B, 4, 4) (REP-103); one generator per scan
    (each draws the same amount whatever the batch, so results do not depend on batching).
    `model` turns first hits into returns (services.sim.sensor_model)."""
    B = len(T_map_base)
    K = pattern.n_rays
    f32 = np.float32
    # Per-scan random numbers, drawn up front in a fixed order.
    phase = np.empty(B)
    u_pass = np.empty((MAX_PASSES, B, K), f32)
    u_drop = np.empty((B, K), f32)
    u_depth = np.empty((B, K), f32)
    n_range = np.empty((B, K), f32)
    n_int = np.empty((B, K), f32)
    for b, g in enumerate(rngs):
        phase[b] = g.uniform(0.0, pattern.azimuth_step)
        u_pass[:, b] = g.random((MAX_PASSES, K), dtype=f32)
        u_drop[b] = g.random(K, dtype=f32)
        u_depth[b] = g.random(K, dtype=f32)
        n_range[b] = g.standard_normal(K, dtype=f32)
        n_int[b] = g.standard_normal(K, dtype=f32)
    # Ray directions in the NCLT body frame (the scan's azimuth phase applied), then in the map.
    M_body = (T_BODY_SENSOR[:3, :3] @ _rz(phase)).astype(f32)  # (B, 3, 3) body <- turned sensor
    d_body = np.matmul(pattern.dirs_sensor.astype(f32)[None], M_body.transpose(0, 2, 1))  # (B, K, 3)
    R_map_body = (T_map_base[:, :3, :3] @ F_NED_TO_REP103).astype(f32)
    dirs = np.matmul(d_body, R_map_body.transpose(0, 2, 1)).reshape(-1, 3)
    d_body = d_body.reshape(-1, 3)
    o_scan = (T_map_base @ T_BASE_SENSOR)[:, :3, 3].astype(f32)  # (B, 3) sensor origins
    origins = np.repeat(o_scan, K, axis=0)
    t, prim, normal = scene.cast(origins, dirs)
    # Semi-transparent surfaces: a ray passes with probability 1 - opacity and is cast on.
    u_pass_ray = u_pass.reshape(MAX_PASSES, -1)  # (MAX_PASSES, B*K)
    active = np.flatnonzero(prim >= 0)  # rays whose latest hit may still let them through
    for level in range(MAX_PASSES):
        op = scene.mesh.opacity[prim[active]]
        idx = active[u_pass_ray[level, active] * 255.0 >= op]
        if len(idx) == 0:
            break
        start = t[idx] + PASS_EPS
        t2, p2, n2 = scene.cast(origins[idx] + dirs[idx] * start[:, None], dirs[idx])
        t[idx] = np.where(p2 >= 0, start + t2, np.inf)
        prim[idx] = p2
        normal[idx] = n2
        active = idx[p2 >= 0]
    hits = RayHits(t=t, prim=prim, normal=normal, dirs=dirs, d_body=d_body, o_scan=o_scan, K=K,
                   u_drop=u_drop.reshape(-1), u_depth=u_depth.reshape(-1), n_range=n_range.reshape(-1),
                   n_int=n_int.reshape(-1))
    keep, pts, inten, kind = model(hits, scene.arrays, cfg, T_BODY_SENSOR[:3, 3])
    out = []
    for b in range(B):
        sl = slice(b * K, (b + 1) * K)
        k = keep[sl]
        out.append(LidarScan(pts[sl][k], inten[sl][k], pattern.laser_id[k], kind[sl][k]))
    return out
