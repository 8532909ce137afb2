"""A top view of a Foxglove export (`hyloc export png`): the NDT map's cells coloured by height, the ground
truth, the estimate, the GP seeds and the particles, all in `map` — the README's screenshot-equivalent, drawn
from what the Foxglove app would show (the protobuf messages of the exported file)."""

from __future__ import annotations

import io
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common import topics
from common.foxglove_channels import TOPIC_MAP
from services.export.foxglove_read import FoxgloveRecord

MAX_PARTICLE_POINTS = 30_000
JUMP_M = 5.0  # a longer step between consecutive ground-truth poses is a kidnap: the track is not joined there


@dataclass
class TopView:
    """map_xy (M, 2) m and map_rgb (M, 3) of the map cells; gt, estimate, seeds (N, 2) m in `map`;
    particles: one (K, 2) array per particle set, in time order."""

    map_xy: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    map_rgb: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    gt: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    estimate: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    seeds: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    particles: list[NDArray[np.float64]] = field(default_factory=list)


def _xy(poses: list[object]) -> NDArray[np.float64]:
    return np.array([[p.position.x, p.position.y] for p in poses], np.float64).reshape(-1, 2)  # type: ignore[attr-defined]


def collect(records: Iterable[FoxgloveRecord], robot: str = topics.DEFAULT_ROBOT) -> TopView:
    """The top view's data from the decoded messages of a Foxglove export."""
    p = "/" + topics.prefix(robot)
    gt, est, seeds = f"{p}/{topics.GROUND_TRUTH}", f"{p}/{topics.MCL_POSE}", f"{p}/{topics.GP_SEED}"
    particles = f"{p}/{topics.MCL_PARTICLES}"
    view = TopView()
    tracks: dict[str, list[object]] = {gt: [], est: [], seeds: []}
    for r in records:
        m = r.message
        if r.topic in tracks:
            tracks[r.topic].append(m.pose)
        elif r.topic == particles:
            view.particles.append(_xy(list(m.poses)))
        elif r.topic == TOPIC_MAP:  # the newest map wins (a live bridge re-sends it)
            prims = [prim for e in m.entities for prim in (*e.cubes, *e.spheres)]
            view.map_xy = _xy([prim.pose for prim in prims])
            view.map_rgb = np.array([[c.color.r, c.color.g, c.color.b] for c in prims], np.float64).reshape(-1, 3)
    view.gt, view.estimate, view.seeds = _xy(tracks[gt]), _xy(tracks[est]), _xy(tracks[seeds])
    return view


def break_jumps(xy: NDArray[np.float64], jump_m: float = JUMP_M) -> NDArray[np.float64]:
    """(N, 2) track -> the same with a NaN row wherever consecutive points are more than jump_m apart (a line
    plot then leaves the jump out)."""
    if len(xy) < 2:
        return xy
    cut = np.flatnonzero(np.linalg.norm(np.diff(xy, axis=0), axis=1) > jump_m) + 1
    return np.insert(xy, cut, np.nan, axis=0)


def render(view: TopView, title: str = "") -> bytes:
    """The top view as PNG bytes (matplotlib, Agg; the caller writes them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 7.0), dpi=100)
    if len(view.map_xy):
        ax.scatter(view.map_xy[:, 0], view.map_xy[:, 1], c=view.map_rgb, s=1.0, marker="s", linewidths=0,
                   label="NDT map cells (by height)")
    if view.particles:
        every = np.concatenate(view.particles)
        step = max(1, len(every) // MAX_PARTICLE_POINTS)
        ax.scatter(every[::step, 0], every[::step, 1], s=2.0, color="tab:purple", alpha=0.3, linewidths=0,
                   label="particles")
    if len(view.seeds):
        ax.scatter(view.seeds[:, 0], view.seeds[:, 1], s=5, color="tab:orange", alpha=0.5, linewidths=0,
                   label="GP seeds (System 1)")
    if len(view.gt):
        gt = break_jumps(view.gt)
        ax.plot(gt[:, 0], gt[:, 1], "-", color="black", lw=1.2, zorder=5, label="ground truth")
        ax.plot(view.gt[:1, 0], view.gt[:1, 1], "o", color="black", ms=3, mfc="none", zorder=5, label="start")
    if len(view.estimate):
        ax.plot(view.estimate[:, 0], view.estimate[:, 1], ".", color="tab:red", ms=2.5, zorder=4,
                label="estimate (System 2, mcl/pose)")
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ax.set_aspect("equal")
    ax.set_title(title or "hyloc: top view of a Foxglove export")
    ax.legend(loc="upper right", fontsize=7, markerscale=2)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
