"""A PNG map of the simulated world with every session's route (training blue, test red).

Drawn North up and East right (the map frame is x North, y West, so East = -y).
"""

from __future__ import annotations

import datetime
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.patches import Circle, Polygon

from services.sim.core import SessionPlan
from services.sim.meshes import Kind
from services.sim.world import World


def _en(xy: np.ndarray) -> np.ndarray:
    """map (x North, y West) -> plot (East, North)."""
    xy = np.atleast_2d(xy)
    return np.c_[-xy[:, 1], xy[:, 0]]


def _rect(c: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    pts = [(length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2), (-length / 2, width / 2)]
    return _en(np.array([c + [cy * a - sy * b, sy * a + cy * b] for a, b in pts]))


def _plot_containers(ax: plt.Axes, world: World) -> None:
    """Container slots of a yard, shaded by how many containers the base layout stacks there."""
    st = world.containers
    assert st is not None
    polys = [Polygon(_rect(c, yaw, length, st.width), closed=True)
             for c, yaw, length in zip(st.xy, st.yaw, st.length, strict=True)]
    pc = PatchCollection(polys, cmap="Oranges", zorder=3, edgecolor="#7a4a1a", linewidth=0.2)
    pc.set_array(st.base / max(st.max_tiers, 1))
    pc.set_clim(0, 1)
    ax.add_collection(pc)


def plot_world(world: World, plans: dict[str, SessionPlan], path: str | Path, title: str = "") -> None:
    """Write the map PNG to `path`."""
    x0, x1, y0, y1 = world.extent
    span = max(x1 - x0, y1 - y0)
    fig, ax = plt.subplots(figsize=(13, max(9.0 * (x1 - x0) / (y1 - y0), 5.0) + 1.0), dpi=110)
    ax.set_facecolor("#eef3e6")
    net = world.network
    # Paths: held-out edges dashed (never driven in training).
    for e, pl in enumerate(net.polylines):
        ax.plot(*_en(pl).T, color="#b9b2a6", lw=2.2 if net.half_width[e] > 2 else 1.2, zorder=1,
                ls="--" if net.held_out[e] else "-", solid_capstyle="round")
    for e in np.flatnonzero(net.held_out).tolist():  # on top of the routes that drive them
        ax.plot(*_en(net.polylines[e]).T, color="#8e3fbf", lw=1.0, ls=(0, (2, 2)), zorder=8)
    for c, yaw, size in world.lots:
        ax.add_patch(Polygon(_rect(c, yaw, *size), closed=True, fc="#d0d0d0", ec="#9a9a9a", lw=0.6, zorder=1))
    for site in world.sites:
        d0 = datetime.date.fromordinal(site.start).isoformat()
        d1 = datetime.date.fromordinal(site.end).isoformat()
        ax.add_patch(Polygon(_rect(site.centre, site.yaw, *site.size), closed=True, fc="#ffb34780",
                             ec="#e07b00", lw=1.0, hatch="///", zorder=2))
        ax.annotate(f"construction\n{d0}..{d1}", _en(site.centre)[0], fontsize=6, ha="center", va="center",
                    color="#8a4b00", zorder=6)
    hmax = max((b[3] for b in world.buildings), default=1.0)
    polys = [Polygon(_rect(c, yaw, *size), closed=True) for c, yaw, size, _ in world.buildings]
    if polys:
        heights = np.array([b[3] for b in world.buildings])
        pc = PatchCollection(polys, cmap="Greys", zorder=3, edgecolor="#555555", linewidth=0.4)
        pc.set_array(0.3 + 0.6 * heights / hmax)
        pc.set_clim(0, 1)
        ax.add_collection(pc)
    if world.containers is not None and len(world.containers.xy):
        _plot_containers(ax, world)
    if world.walls:
        colours = {int(Kind.WALL): "#8b5a2b", int(Kind.FENCE): "#7f7f7f", int(Kind.HEDGE): "#3d7a2f"}
        segs = [_en(np.array([a, b])) for a, b, _ in world.walls]
        ax.add_collection(LineCollection(segs, colors=[colours[k] for *_, k in world.walls], lw=1.2, zorder=3))
    t = world.trees
    if len(t.xy):
        circles = [Circle(_en(p)[0], r) for p, r in zip(t.xy, t.crown_r, strict=True)]
        ax.add_collection(PatchCollection(circles, facecolor=np.where(t.conifer[:, None], [[0.1, 0.35, 0.15, 0.75]],
                                                                       [[0.35, 0.65, 0.25, 0.55]]),
                                          edgecolor="none", zorder=4))
    if len(world.poles_xy):
        pe = _en(world.poles_xy)
        ax.scatter(pe[:, 0], pe[:, 1], s=2, c="k", zorder=5, lw=0)
    if len(world.parking_xy):
        ke = _en(world.parking_xy)
        ax.scatter(ke[:, 0], ke[:, 1], s=3, c="#6a6a9a", marker="s", zorder=2, lw=0)
    # Routes.
    train = [d for d, p in plans.items() if p.spec.role == "train"]
    test = [d for d, p in plans.items() if p.spec.role == "test"]
    blues = plt.get_cmap("winter")
    reds = plt.get_cmap("autumn")
    for k, d in enumerate(train):
        xy = plans[d].trajectory.T_map_base[:, :2, 3]
        ax.plot(*_en(xy).T, color=blues(k / max(len(train) - 1, 1)), lw=1.0, alpha=0.85, zorder=7,
                label=f"train {d}")
    for k, d in enumerate(test):
        xy = plans[d].trajectory.T_map_base[:, :2, 3]
        ax.plot(*_en(xy).T, color=reds(k / max(len(test) - 1, 1) * 0.85), lw=1.0, alpha=0.85, zorder=7,
                ls=(0, (3, 1.5)), label=f"test {d}" + (" (new segments)" if plans[d].new_segment_m > 1 else ""))
    home = _en(net.nodes[net.home])[0]
    ax.plot(*home, marker="*", ms=12, color="gold", mec="k", zorder=8, label="start (home)")
    pad = 0.03 * span + 5
    ax.set_xlim(-y1 - pad, -y0 + pad)
    ax.set_ylim(x0 - pad, x1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_title(title or "simulated campus")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    legend = ("paths: grey; purple dashes = held out of training\nbuildings: darker = taller\n"
              "green: trees (dark: conifers); dots: poles\nbrown/grey/green lines: walls/fences/hedges\n"
              "grey boxes: parking lots; orange: construction")
    if world.containers is not None:
        legend += "\ncontainers (base layout): darker = higher stack,\nwhite = empty slot; some move every session"
    ax.text(1.01, 0.0, legend, transform=ax.transAxes, fontsize=7, va="bottom")
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
