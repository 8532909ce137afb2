"""hyloc messages -> Foxglove-typed messages (foxglove-sdk's protobuf schemas): the one mapping that
`hyloc export foxglove` (offline, to MCAP) and the `hyloc foxglove` bridge (live, over WebSocket) share, hence
common/. Pure: no files, no bus, no wall clock; `ChannelSet` binds the result to an SDK context (a sink).

Channels (topic -> Foxglove schema), for robot R:
- `/hyloc/R/lidar/points` PointCloud in `base_link` (fields x, y, z f32, intensity u8, ring u8; 16-byte stride);
- `/tf` FrameTransform, the estimate's tree: `map -> odom` (from `tf/map_odom`, else from `mcl/pose` and the
  odometry at its stamp) and `odom -> base_link` (odometry);
- `/tf_ground_truth` FrameTransform, the ground truth's tree with its own frames: `map -> gt/odom`
  (T_map_base_gt · T_odom_base⁻¹ at the ground truth's stamp) and `gt/odom -> gt/base_link` (odometry);
- `/hyloc/R/mcl/pose`, `/hyloc/R/ground_truth`, `/hyloc/R/gp/seed` PoseInFrame in `map`;
- `/hyloc/R/gp/seed/covariance` SceneUpdate: every seed component's position covariance as an ellipsoid
  (seed_sigma σ), heaviest first, opacity by weight (a version-1 seed: its one component);
- `/hyloc/R/gp/seed/components` PosesInFrame in `map`: every seed component's mean pose, heaviest first;
- `/hyloc/R/mcl/particles` PosesInFrame in `map`;
- `/hyloc/R/bev` RawImage mono8;
- `/hyloc/R/log` Log: mcl status changes and replay status (kidnap events as warnings);
- `/hyloc/map` SceneUpdate: the NDT map's cells (cubes or ellipsoids, decimated), from a map file.

Every Foxglove message is logged at its hyloc stamp (sensor time), so transforms and data line up in playback.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import foxglove.channels as fc
import foxglove.messages as fm
import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from common import topics
from common.config import ServiceConfig
from common.errors import DecodeError
from common.geometry import Pose, invert_transform, matrix_to_quat
from common.key_decode import decode_on_key
from common.messages import (
    BevImage,
    Message,
    Odometry,
    ParticleSet,
    PointCloud,
    PoseEstimate,
    PoseSeed,
    PoseStamped,
    ReplayStatus,
    Transform,
    parse_encoding,
)
from common.ndt_map import NdtMap

if TYPE_CHECKING:  # a bare `import foxglove` reads as first-party to isort: the repo has a foxglove/ folder
    from foxglove import Context

FRAME_MAP, FRAME_ODOM, FRAME_BASE = "map", "odom", "base_link"
GT_ODOM, GT_BASE = "gt/odom", "gt/base_link"
TOPIC_TF, TOPIC_TF_GT, TOPIC_MAP = "/tf", "/tf_ground_truth", "/hyloc/map"
#: odometry poses kept to pair a ground truth or estimate with the odometry at its exact stamp
ODOM_MEMORY = 4096

# viridis at 5 stops: enough for a height colouring without importing matplotlib
_VIRIDIS = np.array([[0.267, 0.005, 0.329], [0.229, 0.322, 0.546], [0.128, 0.567, 0.551],
                     [0.369, 0.789, 0.383], [0.993, 0.906, 0.144]])


class FoxgloveViewConfig(ServiceConfig):
    """How hyloc data is drawn in Foxglove (export and live bridge)."""

    map_shape: Literal["cubes", "ellipsoids"] = Field(
        default="cubes", description="NDT cells as cubes of the cell size, or as ellipsoids of map_sigma σ")
    map_max_cells: int = Field(default=20_000, ge=1, description="decimate the NDT map to at most this many cells")
    map_sigma: float = Field(default=2.0, gt=0, description="NDT cell ellipsoids: semi-axes of this many σ")
    seed_sigma: float = Field(default=2.0, gt=0, description="GP seed covariance ellipsoid: semi-axes of this many σ")
    map_alpha: float = Field(default=0.6, gt=0, le=1, description="opacity of the map cells")


@dataclass(frozen=True)
class FoxgloveItem:
    """One Foxglove message to log: topic, the foxglove.messages object, log time (int ns, the hyloc stamp)."""

    topic: str
    message: Any
    log_time_ns: int


@dataclass
class ConvertStats:
    """What the converter saw: hyloc messages converted, payloads that failed to decode (per key, with the
    first error), foreign payloads and other robots' keys skipped, and stamps with no odometry to pair."""

    converted: int = 0
    items: int = 0
    bad: int = 0
    skipped: int = 0
    unpaired: int = 0
    bad_per_key: dict[str, int] = field(default_factory=dict)
    first_error: dict[str, str] = field(default_factory=dict)
    per_topic: dict[str, int] = field(default_factory=dict)


def timestamp(stamp_ns: int) -> fm.Timestamp:
    return fm.Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


def fox_pose(position: NDArray[np.float64], quaternion: NDArray[np.float64]) -> fm.Pose:
    """(3,) m and (4,) x, y, z, w -> foxglove Pose."""
    p, q = position, quaternion
    return fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                   orientation=fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def frame_transform(stamp_ns: int, parent: str, child: str, T_parent_child: NDArray[np.float64]) -> fm.FrameTransform:
    """(4, 4) T_parent_child -> FrameTransform parent -> child."""
    t, q = T_parent_child[:3, 3], matrix_to_quat(T_parent_child[:3, :3])
    return fm.FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=parent, child_frame_id=child,
                             translation=fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                             rotation=fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def height_colours(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M,) heights -> (M, 3) RGB in [0, 1] along viridis over the heights' 2–98 % range."""
    if len(z) == 0:
        return np.zeros((0, 3))
    lo, hi = np.percentile(z, [2, 98])
    s = np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1) * (len(_VIRIDIS) - 1)
    stops = np.arange(len(_VIRIDIS))
    return np.stack([np.interp(s, stops, _VIRIDIS[:, c]) for c in range(3)], axis=1)


def ellipsoid_axes(covs: NDArray[np.float64], n_sigma: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(M, 3, 3) covariances -> (M, 3) full axis lengths (2·n_sigma·√λ, m) and (M, 4) orientations (x, y, z, w)
    of their principal axes (eigenvectors as a right-handed rotation)."""
    lam, V = np.linalg.eigh(covs)
    V = V.copy()
    V[np.linalg.det(V) < 0, :, 2] *= -1  # eigh may return a reflection; a rotation needs det +1
    return 2.0 * n_sigma * np.sqrt(np.maximum(lam, 0.0)), matrix_to_quat(V)


def upper_to_cov(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M, 6) upper triangles xx, xy, xz, yy, yz, zz -> (M, 3, 3) symmetric matrices."""
    i = [0, 1, 2, 1, 3, 4, 2, 4, 5]
    return u[:, i].reshape(-1, 3, 3)


def decimate(n: int, max_n: int) -> NDArray[np.int64]:
    """Indices of at most max_n of n items, evenly spread (deterministic: the same map draws the same)."""
    if n <= max_n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_n).round().astype(np.int64))


_CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                         "formats": ["<f4", "<f4", "<f4", "u1", "u1"], "offsets": [0, 4, 8, 12, 13],
                         "itemsize": 16})
_F32, _U8 = fm.PackedElementFieldNumericType.Float32, fm.PackedElementFieldNumericType.Uint8
_CLOUD_FIELDS = [fm.PackedElementField(name="x", offset=0, type=_F32),
                 fm.PackedElementField(name="y", offset=4, type=_F32),
                 fm.PackedElementField(name="z", offset=8, type=_F32),
                 fm.PackedElementField(name="intensity", offset=12, type=_U8),
                 fm.PackedElementField(name="ring", offset=13, type=_U8)]
_LEVEL_OF = {"initialising": fm.LogLevel.Info, "converging": fm.LogLevel.Info, "localised": fm.LogLevel.Info,
             "lost": fm.LogLevel.Warning}


class FoxgloveConverter:
    """Turns the hyloc messages of one robot into Foxglove messages. Stateful only to pair stamps: it keeps
    the recent odometry (for the `map -> odom` edges) and the last mcl status (to log its changes)."""

    def __init__(self, view: FoxgloveViewConfig | None = None, robot: str = topics.DEFAULT_ROBOT) -> None:
        self.view = view or FoxgloveViewConfig()
        self.robot = topics.check_name(robot, "robot")
        self.stats = ConvertStats()
        self._odom: collections.OrderedDict[int, NDArray[np.float64]] = collections.OrderedDict()
        self._pending: dict[int, list[tuple[str, str, str, NDArray[np.float64]]]] = {}
        self._status: str | None = None
        self._last_map_odom_ns: int | None = None
        p = "/" + topics.prefix(self.robot)
        self.topic_points, self.topic_pose = f"{p}/{topics.LIDAR_POINTS}", f"{p}/{topics.MCL_POSE}"
        self.topic_gt, self.topic_seed = f"{p}/{topics.GROUND_TRUTH}", f"{p}/{topics.GP_SEED}"
        self.topic_seed_cov, self.topic_particles = f"{p}/{topics.GP_SEED}/covariance", f"{p}/{topics.MCL_PARTICLES}"
        self.topic_seed_components = f"{p}/{topics.GP_SEED}/components"
        self.topic_bev, self.topic_log = f"{p}/{topics.BEV}", f"{p}/log"

    def channels(self) -> dict[str, type]:
        """Every topic this converter can produce -> its foxglove.messages class."""
        return {self.topic_points: fm.PointCloud, TOPIC_TF: fm.FrameTransform, TOPIC_TF_GT: fm.FrameTransform,
                self.topic_pose: fm.PoseInFrame, self.topic_gt: fm.PoseInFrame, self.topic_seed: fm.PoseInFrame,
                self.topic_seed_cov: fm.SceneUpdate, self.topic_seed_components: fm.PosesInFrame,
                self.topic_particles: fm.PosesInFrame,
                self.topic_bev: fm.RawImage, self.topic_log: fm.Log, TOPIC_MAP: fm.SceneUpdate}

    # ------------------------------------------------------------------ entry points
    def convert_payload(self, key: str, payload: bytes, encoding: str) -> list[FoxgloveItem]:
        """A bus sample or recorded message -> Foxglove items. A payload that fails to decode as its key's message
        (garbage, or a message on the wrong key) is counted (per key, first error kept) and gives nothing; so do
        foreign payloads and other robots' keys (skipped)."""
        parsed = topics.suffix_of(key)
        if parsed is None or parsed[0] != self.robot or parse_encoding(encoding) is None:
            self.stats.skipped += 1
            return []
        try:
            msg = decode_on_key(key, payload)
        except DecodeError as e:
            self.stats.bad += 1
            self.stats.bad_per_key[key] = self.stats.bad_per_key.get(key, 0) + 1
            self.stats.first_error.setdefault(key, str(e))
            return []
        return self.convert(msg)

    def convert(self, msg: Message) -> list[FoxgloveItem]:
        """One decoded hyloc message -> its Foxglove items (possibly none, e.g. an estimate while initialising)."""
        handler = _HANDLERS.get(type(msg))
        items: list[FoxgloveItem] = handler(self, msg) if handler is not None else []
        self.stats.converted += 1
        self.stats.items += len(items)
        for it in items:
            self.stats.per_topic[it.topic] = self.stats.per_topic.get(it.topic, 0) + 1
        return items

    def map_scene(self, ndt_map: NdtMap, stamp_ns: int) -> FoxgloveItem:
        """The NDT map's finest level as one SceneUpdate entity in `map`, decimated to view.map_max_cells,
        coloured by height; cubes of the cell size or ellipsoids of the cell covariances."""
        lv = ndt_map.fine
        idx = decimate(len(lv), self.view.map_max_cells)
        means = lv.means[idx]
        rgb = height_colours(means[:, 2])
        a = self.view.map_alpha
        colours = [fm.Color(r=float(c[0]), g=float(c[1]), b=float(c[2]), a=a) for c in rgb]
        entity: dict[str, Any] = {}
        if self.view.map_shape == "cubes":
            r = float(lv.resolution)
            size, ident = fm.Vector3(x=r, y=r, z=r), np.array([0.0, 0.0, 0.0, 1.0])
            entity["cubes"] = [fm.CubePrimitive(pose=fox_pose(m, ident), size=size, color=c)
                               for m, c in zip(means, colours, strict=True)]
        else:
            sizes, quats = ellipsoid_axes(upper_to_cov(lv.covs[idx]), self.view.map_sigma)
            entity["spheres"] = [fm.SpherePrimitive(pose=fox_pose(m, q), size=fm.Vector3(x=s[0], y=s[1], z=s[2]),
                                                    color=c)
                                 for m, q, s, c in zip(means, quats, sizes.tolist(), colours, strict=True)]
        meta = [fm.KeyValuePair(key="world_id", value=ndt_map.world_id),
                fm.KeyValuePair(key="cells", value=f"{len(idx)} of {len(lv)} at {lv.resolution:g} m")]
        scene = fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=timestamp(stamp_ns), frame_id=FRAME_MAP,
                                                         id="ndt_map", metadata=meta, **entity)])
        self.stats.per_topic[TOPIC_MAP] = self.stats.per_topic.get(TOPIC_MAP, 0) + 1
        return FoxgloveItem(TOPIC_MAP, scene, stamp_ns)

    # ------------------------------------------------------------------ per message type
    def _via_odom(self, stamp_ns: int, topic: str, parent: str, child: str,
                  T_parent_base: NDArray[np.float64]) -> list[FoxgloveItem]:
        """The edge parent -> child (an odom frame) = T_parent_base · T_odom_base⁻¹ at stamp_ns. Keys arrive in
        any order (Zenoh orders per key only), so a pose whose odometry has not come yet waits for it."""
        T_odom_base = self._odom.get(stamp_ns)
        if T_odom_base is None:
            self._pending.setdefault(stamp_ns, []).append((topic, parent, child, T_parent_base))
            while len(self._pending) > ODOM_MEMORY:
                self.stats.unpaired += len(self._pending.pop(next(iter(self._pending))))
            return []
        return self._edge(stamp_ns, topic, parent, child, T_parent_base @ invert_transform(T_odom_base))

    def _edge(self, stamp_ns: int, topic: str, parent: str, child: str,
              T_parent_child: NDArray[np.float64]) -> list[FoxgloveItem]:
        """(4, 4) T_parent_child (here map -> odom or map -> gt/odom) on its tree's topic."""
        if topic == TOPIC_TF:
            return self._map_odom(stamp_ns, T_parent_child)
        return [FoxgloveItem(topic, frame_transform(stamp_ns, parent, child, T_parent_child), stamp_ns)]

    def finish(self) -> None:
        """End of the stream: poses still waiting for their odometry are counted unpaired."""
        self.stats.unpaired += sum(len(v) for v in self._pending.values())
        self._pending.clear()

    def _map_odom(self, stamp_ns: int, T_map_odom: NDArray[np.float64]) -> list[FoxgloveItem]:
        # mcl sends tf/map_odom and mcl/pose for the same scan: one map -> odom edge per stamp is enough
        if self._last_map_odom_ns == stamp_ns:
            return []
        self._last_map_odom_ns = stamp_ns
        return [FoxgloveItem(TOPIC_TF, frame_transform(stamp_ns, FRAME_MAP, FRAME_ODOM, T_map_odom), stamp_ns)]

    def _points(self, msg: PointCloud) -> list[FoxgloveItem]:
        buf = np.zeros(len(msg.points), _CLOUD_DTYPE)
        buf["x"], buf["y"], buf["z"] = msg.points[:, 0], msg.points[:, 1], msg.points[:, 2]
        buf["intensity"], buf["ring"] = msg.intensity, msg.ring
        cloud = fm.PointCloud(timestamp=timestamp(msg.stamp_ns), frame_id=msg.frame_id or FRAME_BASE,
                              pose=fox_pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])),
                              point_stride=_CLOUD_DTYPE.itemsize, fields=_CLOUD_FIELDS, data=buf.tobytes())
        return [FoxgloveItem(self.topic_points, cloud, msg.stamp_ns)]

    def _odometry(self, msg: Odometry) -> list[FoxgloveItem]:
        T_odom_base = msg.T_odom_base.matrix()
        self._odom[msg.stamp_ns] = T_odom_base
        while len(self._odom) > ODOM_MEMORY:
            self._odom.popitem(last=False)
        t = msg.stamp_ns
        items = [FoxgloveItem(TOPIC_TF, frame_transform(t, FRAME_ODOM, FRAME_BASE, T_odom_base), t),
                 FoxgloveItem(TOPIC_TF_GT, frame_transform(t, GT_ODOM, GT_BASE, T_odom_base), t)]
        for topic, parent, child, T_parent_base in self._pending.pop(t, []):
            items += self._edge(t, topic, parent, child, T_parent_base @ invert_transform(T_odom_base))
        return items

    def _in_frame(self, topic: str, stamp_ns: int, pose: Pose) -> FoxgloveItem:
        return FoxgloveItem(topic, fm.PoseInFrame(timestamp=timestamp(stamp_ns), frame_id=FRAME_MAP,
                                                  pose=fox_pose(pose.position, pose.quaternion)), stamp_ns)

    def _ground_truth(self, msg: PoseStamped) -> list[FoxgloveItem]:
        t = msg.stamp_ns
        return [self._in_frame(self.topic_gt, t, msg.T_map_base),
                *self._via_odom(t, TOPIC_TF_GT, FRAME_MAP, GT_ODOM, msg.T_map_base.matrix())]

    def _estimate(self, msg: PoseEstimate) -> list[FoxgloveItem]:
        t = msg.source_stamp_ns
        items: list[FoxgloveItem] = []
        if msg.status != self._status:
            text = f"mcl: {self._status or 'start'} -> {msg.status} (particles {msg.n_particles}, " \
                   f"n_eff {msg.n_eff:.1f}, update {msg.update_ms:.1f} ms)"
            items.append(FoxgloveItem(self.topic_log, fm.Log(timestamp=timestamp(t), level=_LEVEL_OF[msg.status],
                                                             message=text, name="mcl"), t))
            self._status = msg.status
        if msg.T_map_base is None:  # initialising: there is no estimate to draw (none is invented)
            return items
        items.append(self._in_frame(self.topic_pose, t, msg.T_map_base))
        return items + self._via_odom(t, TOPIC_TF, FRAME_MAP, FRAME_ODOM, msg.T_map_base.matrix())

    def _transform(self, msg: Transform) -> list[FoxgloveItem]:
        return self._map_odom(msg.stamp_ns, msg.T_map_odom.matrix())

    def _seed(self, msg: PoseSeed) -> list[FoxgloveItem]:
        """The seed's best guess (the heaviest component) as a pose; every component as a pose and an ellipsoid,
        heaviest first, its opacity by its weight relative to the heaviest (so a weak look-alike stays visible
        but faint)."""
        t = msg.source_stamp_ns
        comps = sorted(msg.components, key=lambda c: -c.weight)  # stable; a v2 seed is sorted already
        covs = np.stack([c.position_cov for c in comps])
        sizes, quats = ellipsoid_axes(covs, self.view.seed_sigma)
        w_max = comps[0].weight
        spheres = [fm.SpherePrimitive(pose=fox_pose(c.position, q), size=fm.Vector3(x=s[0], y=s[1], z=s[2]),
                                      color=fm.Color(r=1.0, g=0.55, b=0.0, a=0.1 + 0.4 * c.weight / w_max))
                   for c, q, s in zip(comps, quats, sizes.tolist(), strict=True)]
        meta = [fm.KeyValuePair(key="sigma", value=", ".join(f"{math.sqrt(max(v, 0.0)):.2f}"
                                                             for v in np.diag(msg.position_cov))),
                fm.KeyValuePair(key="weights", value=", ".join(f"{c.weight:.3g}" for c in comps))]
        scene = fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=timestamp(t), frame_id=FRAME_MAP, id="gp_seed",
                                                         spheres=spheres, metadata=meta)])
        means = fm.PosesInFrame(timestamp=timestamp(t), frame_id=FRAME_MAP,
                                poses=[fox_pose(c.position, c.quaternion) for c in comps])
        return [self._in_frame(self.topic_seed, t, Pose(msg.position, msg.quaternion)),
                FoxgloveItem(self.topic_seed_cov, scene, t), FoxgloveItem(self.topic_seed_components, means, t)]

    def _particles(self, msg: ParticleSet) -> list[FoxgloveItem]:
        t = msg.source_stamp_ns
        P = np.asarray(msg.poses, np.float64)
        poses = [fox_pose(row[:3], row[3:]) for row in P]
        return [FoxgloveItem(self.topic_particles, fm.PosesInFrame(timestamp=timestamp(t), frame_id=FRAME_MAP,
                                                                   poses=poses), t)]

    def _bev(self, msg: BevImage) -> list[FoxgloveItem]:
        img = np.ascontiguousarray(msg.image)
        h, w = img.shape
        raw = fm.RawImage(timestamp=timestamp(msg.stamp_ns), frame_id=msg.frame_id or FRAME_BASE, width=w,
                          height=h, encoding="mono8", step=w, data=img.tobytes())
        return [FoxgloveItem(self.topic_bev, raw, msg.stamp_ns)]

    def _replay(self, msg: ReplayStatus) -> list[FoxgloveItem]:
        t = msg.stamp_ns
        rate = "max" if msg.rate is None else f"{msg.rate:g}"
        items = [FoxgloveItem(self.topic_log, fm.Log(
            timestamp=timestamp(t), level=fm.LogLevel.Info, name="replay",
            message=f"replay {msg.source} {msg.session}: {msg.state} {100 * msg.progress:.0f} % "
                    f"(rate {rate}, {msg.messages_published} messages)"), t)]
        for ev in msg.events:
            items.append(FoxgloveItem(self.topic_log, fm.Log(
                timestamp=timestamp(t), level=fm.LogLevel.Warning, name="replay",
                message="replay event: " + ", ".join(f"{k}={v}" for k, v in sorted(ev.items()))), t))
        return items


_HANDLERS: dict[type, Any] = {
    PointCloud: FoxgloveConverter._points, Odometry: FoxgloveConverter._odometry,
    PoseStamped: FoxgloveConverter._ground_truth, PoseEstimate: FoxgloveConverter._estimate,
    Transform: FoxgloveConverter._transform, PoseSeed: FoxgloveConverter._seed,
    ParticleSet: FoxgloveConverter._particles, BevImage: FoxgloveConverter._bev,
    ReplayStatus: FoxgloveConverter._replay,
}


class ChannelSet:
    """Typed foxglove-sdk channels of one context (an MCAP writer or a WebSocket server is its sink), created
    on first use or all at once (`declare`, so a live client sees every channel advertised at once)."""

    def __init__(self, context: Context, types: dict[str, type]) -> None:
        self._context = context
        self._types = types
        self._channels: dict[str, Any] = {}

    def declare(self, topic_names: list[str] | None = None) -> None:
        for t in topic_names if topic_names is not None else list(self._types):
            self._channel(t)

    def _channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            cls = getattr(fc, self._types[topic].__name__ + "Channel")
            ch = self._channels[topic] = cls(topic, context=self._context)
        return ch

    def log(self, items: list[FoxgloveItem]) -> None:
        for it in items:
            self._channel(it.topic).log(it.message, log_time=it.log_time_ns)

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
