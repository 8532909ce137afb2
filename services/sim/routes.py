"""The path network, the route each session drives, and its 100 Hz trajectory.

- Network: a jittered grid of nodes; a share of the grid edges is removed (keeping the graph
  connected), many are bowed into curves; a share is *held out*: no training session drives it,
  later test sessions do ("new route segments").
- Route: from the home node (NCLT sessions start near the same building), a walk over the
  allowed edges that prefers edges this session and earlier sessions drove least, so training
  sessions spread over the campus; test sessions drive only edges training drove, plus held-out
  edges when their date allows it. U-turns at dead ends get a small loop.
- Trajectory: the route polyline smoothed into curves, offset laterally per session (a person
  driving the Segway never retraces a line), a speed profile with curvature and acceleration
  limits and random stops, sampled at 100 Hz; orientation follows the terrain normal plus the
  Segway's balancing pitch (leaning into acceleration) and small roll/pitch oscillation.
All in the REP-103 `map` frame (x North, y West, z up).
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d
from scipy.signal import lfilter

from common.geometry import make_transform

F64 = NDArray[np.float64]


@dataclass
class PathNetwork:
    """Nodes (n, 2) m; edges (m, 2) node indices; per edge a polyline from its first to its second
    node sampled at ~1 m, its length, half width and whether it is held out of training."""

    nodes: F64
    edges: NDArray[np.int64]
    polylines: list[F64]
    lengths: F64
    half_width: F64
    held_out: NDArray[np.bool_]
    home: int

    def incident(self) -> list[list[int]]:
        """node -> list of incident edge indices."""
        inc: list[list[int]] = [[] for _ in range(len(self.nodes))]
        for e, (a, b) in enumerate(self.edges.tolist()):
            inc[a].append(e)
            inc[b].append(e)
        return inc

    def other(self, e: int, node: int) -> int:
        a, b = self.edges[e]
        return int(b if a == node else a)

    def edge_points(self, e: int, from_node: int) -> F64:
        p = self.polylines[e]
        return p if self.edges[e, 0] == from_node else p[::-1]


def _connected(n_nodes: int, edges: list[tuple[int, int]]) -> bool:
    if n_nodes == 0:
        return True
    adj: list[list[int]] = [[] for _ in range(n_nodes)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen = {0}
    q = deque([0])
    while q:
        u = q.popleft()
        for v in adj[u]:
            if v not in seen:
                seen.add(v)
                q.append(v)
    return len(seen) == n_nodes


def _bowed_polyline(a: F64, b: F64, bow: float, step: float = 1.0) -> F64:
    """Quadratic Bézier from a to b whose control point is `bow` metres off the chord."""
    d = b - a
    length = float(np.hypot(*d))
    n = max(int(np.ceil(length / step)), 2)
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    normal = np.array([-d[1], d[0]]) / max(length, 1e-9)
    c = (a + b) / 2 + 2.0 * bow * normal  # control point: the curve's apex is `bow` off the chord
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * c + t**2 * b


def generate_network(x_range: tuple[float, float], y_range: tuple[float, float], spacing: float,
                     removal: float, curviness: float, held_out_fraction: float,
                     rng: np.random.Generator, jitter: float = 0.18, spacing_y: float | None = None
                     ) -> PathNetwork:
    """A jittered-grid path network inside the rectangle x_range x y_range (metres): nodes every
    ~`spacing` along x and `spacing_y` (default: the same) along y, moved by up to `jitter` x the
    cell size (0: a regular grid, as a container yard's aisles)."""
    nx = max(round((x_range[1] - x_range[0]) / spacing) + 1, 2)
    ny = max(round((y_range[1] - y_range[0]) / (spacing if spacing_y is None else spacing_y)) + 1, 2)
    gx = np.linspace(x_range[0], x_range[1], nx)
    gy = np.linspace(y_range[0], y_range[1], ny)
    sx, sy = gx[1] - gx[0], gy[1] - gy[0]
    nodes = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    # Drawn even when jitter is 0: the stream stays aligned with the jittered presets.
    nodes = nodes + rng.uniform(-jitter, jitter, nodes.shape) * [sx, sy]
    idx = np.arange(nx * ny).reshape(nx, ny)
    edges = [(int(idx[i, j]), int(idx[i + 1, j])) for i in range(nx - 1) for j in range(ny)]
    edges += [(int(idx[i, j]), int(idx[i, j + 1])) for i in range(nx) for j in range(ny - 1)]
    # Remove edges at random, keeping the network connected and no node isolated.
    order = rng.permutation(len(edges))
    n_remove = round(removal * len(edges))
    kept = list(edges)
    removed = 0
    for k in order.tolist():
        if removed >= n_remove:
            break
        trial = [e for e in kept if e != edges[k]]
        deg = np.bincount(np.array(trial).ravel(), minlength=len(nodes)) if trial else np.zeros(len(nodes))
        if np.all(deg >= 1) and _connected(len(nodes), trial):
            kept = trial
            removed += 1
    E = np.array(kept, dtype=np.int64)
    polylines, lengths = [], []
    for a, b in E.tolist():
        pa, pb = nodes[a], nodes[b]
        bow = 0.0
        if rng.random() < 0.5:
            bow = rng.normal(0.0, curviness) * float(np.hypot(*(pb - pa)))
        pl = _bowed_polyline(pa, pb, bow)
        polylines.append(pl)
        lengths.append(float(np.sum(np.hypot(*np.diff(pl, axis=0).T))))
    half_width = np.where(rng.random(len(E)) < 0.2, 3.0, 1.3)  # service roads and sidewalks
    centre = np.array([np.mean(x_range), np.mean(y_range)])
    home = int(np.argmin(np.hypot(*(nodes - centre).T)))
    held = _choose_held_out(len(nodes), E, home, held_out_fraction, rng)
    return PathNetwork(nodes=nodes, edges=E, polylines=polylines, lengths=np.array(lengths),
                       half_width=half_width, held_out=held, home=home)


def _choose_held_out(n_nodes: int, E: NDArray[np.int64], home: int, fraction: float,
                     rng: np.random.Generator) -> NDArray[np.bool_]:
    """Edges away from home whose removal keeps the training network connected."""
    held = np.zeros(len(E), bool)
    want = round(fraction * len(E))
    for k in rng.permutation(len(E)).tolist():
        if held.sum() >= want:
            break
        if home in E[k]:
            continue
        trial = held.copy()
        trial[k] = True
        if _connected(n_nodes, [tuple(e) for e in E[~trial].tolist()]):
            held = trial
    return held


# --------------------------------------------------------------------------- routes


@dataclass
class Route:
    """Edges in driving order with direction, and the polyline they make (~1 m samples).
    `edge_of_point` (k,) labels each polyline point with its edge; `reversals` are the indices of
    points where the route turns back at a dead end (the robot stops and turns in place there)."""

    edges: list[tuple[int, int]]  # (edge, from_node)
    points: F64
    edge_of_point: NDArray[np.int64]
    reversals: list[int] = field(default_factory=list)

    def legs(self) -> list[tuple[int, int]]:
        """[start, stop) point ranges between reversals; consecutive legs share the turning point."""
        cuts = [0, *self.reversals, len(self.points) - 1]
        return [(a, b + 1) for a, b in itertools.pairwise(cuts) if b > a]


def _shortest_path(net: PathNetwork, allowed: NDArray[np.bool_], start: int, goal_edges: set[int]
                   ) -> list[tuple[int, int]] | None:
    """Edges (edge, from_node) from `start` to the nearer end of any goal edge (Dijkstra on length)."""
    inc = net.incident()
    dist = {start: 0.0}
    prev: dict[int, tuple[int, int]] = {}
    heap = [(0.0, start)]
    goal_nodes = {int(n) for e in goal_edges for n in net.edges[e]}
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist.get(u, np.inf):
            continue
        if u in goal_nodes:
            path = []
            while u != start:
                e, p = prev[u]
                path.append((e, p))
                u = p
            return path[::-1]
        for e in inc[u]:
            if not allowed[e]:
                continue
            v = net.other(e, u)
            nd = d + net.lengths[e]
            if nd < dist.get(v, np.inf):
                dist[v] = nd
                prev[v] = (e, u)
                heapq.heappush(heap, (nd, v))
    return None


def node_distances(net: PathNetwork, allowed: NDArray[np.bool_], start: int) -> F64:
    """Shortest driving distance (n,) from `start` to every node over allowed edges (inf: unreachable)."""
    inc = net.incident()
    dist = np.full(len(net.nodes), np.inf)
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        for e in inc[u]:
            if allowed[e]:
                v = net.other(e, u)
                if d + net.lengths[e] < dist[v]:
                    dist[v] = d + net.lengths[e]
                    heapq.heappush(heap, (dist[v], v))
    return dist


def plan_route(net: PathNetwork, allowed: NDArray[np.bool_], length_m: float, rng: np.random.Generator,
               visits: NDArray[np.float64], targets: set[int] | None = None) -> Route:
    """Walk from home over allowed edges until `length_m` is driven.

    Edge choice at a node: least driven this session, then least in `visits` (earlier sessions),
    Gumbel noise breaking ties; the previous edge only at a dead end. With `targets` (held-out edges),
    the walk first drives the shortest way to the nearest target and along it.
    """
    inc = net.incident()
    node = net.home
    prev_edge = -1
    seq: list[tuple[int, int]] = []
    here = np.zeros(len(net.edges))
    total = 0.0
    plan: deque[tuple[int, int]] = deque()
    remaining_targets = set(targets or ())
    if remaining_targets:
        path = _shortest_path(net, allowed | net.held_out, node, remaining_targets)
        if path is not None:
            plan.extend(path)
    guard = 0
    while total < length_m and guard < 10000:
        guard += 1
        if plan:
            e, frm = plan.popleft()
            if frm != node:  # plan out of sync (should not happen): drop it
                plan.clear()
                continue
        else:
            if remaining_targets:
                near = [e for e in inc[node] if e in remaining_targets]
                if near:
                    e = near[0]
                    seq.append((e, node))
                    remaining_targets.discard(e)
                    here[e] += 1
                    total += net.lengths[e]
                    prev_edge, node = e, net.other(e, node)
                    continue
            cand = [e for e in inc[node] if allowed[e] or (e in (targets or ()))]
            if not cand:
                break
            if len(cand) > 1 and prev_edge in cand:
                cand.remove(prev_edge)
            score = np.array([3.0 * here[e] + visits[e] for e in cand]) + rng.gumbel(size=len(cand)) * 0.6
            e = cand[int(np.argmin(score))]
        seq.append((e, node))
        remaining_targets.discard(e)
        here[e] += 1
        total += net.lengths[e]
        prev_edge, node = e, net.other(e, node)
    return route_from_edges(net, seq)


def route_from_edges(net: PathNetwork, seq: list[tuple[int, int]]) -> Route:
    """Concatenate edge polylines; note where the route reverses (dead ends)."""
    pts: list[F64] = []
    labels: list[NDArray[np.int64]] = []
    reversals: list[int] = []
    n = 0
    for k, (e, frm) in enumerate(seq):
        p = net.edge_points(e, frm)
        if k > 0:
            p = p[1:]
            if seq[k - 1][0] == e:
                reversals.append(n - 1)
        pts.append(p)
        labels.append(np.full(len(p), e, np.int64))
        n += len(p)
    if not pts:
        p = net.nodes[[net.home, net.home]]
        return Route([], p, np.full(2, -1, np.int64))
    return Route(seq, np.concatenate(pts), np.concatenate(labels), reversals)


# --------------------------------------------------------------------------- trajectory


@dataclass
class Trajectory:
    """Ground-truth motion sampled at 100 Hz from t = 0.

    t_s (M,) seconds; T_map_base (M, 4, 4) REP-103; speed (M,) m/s along the path; edge (M,) the
    network edge under the robot (-1 on turning loops); distance (M,) metres driven so far.
    """

    t_s: F64
    T_map_base: F64
    speed: F64
    edge: NDArray[np.int64]
    distance: F64

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


def _resample(points: F64, step: float) -> tuple[F64, F64]:
    """Polyline -> points at uniform arc length `step`; returns (points, arc length of each)."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    keep = np.r_[True, seg > 1e-6]
    points = points[keep]
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(points, axis=0).T))]
    if s[-1] < step:
        return points[[0, -1]], np.array([0.0, s[-1]])
    q = np.arange(0.0, s[-1] - 0.5 * step, step)
    q = np.r_[q, s[-1]]  # the end point itself (legs meet there)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], 1), q


def smooth_leg(points: F64, labels: NDArray[np.int64], side: float, max_offset: float,
               taper_start: bool, taper_end: bool, rng: np.random.Generator, step: float = 0.25
               ) -> tuple[F64, F64, NDArray[np.int64]]:
    """One leg of a route smoothed and laterally offset, at uniform arc length `step`:
    (xy (k, 2), s (k,), edge label (k,)). The offset is the session's habitual side plus a slow
    wander (20 m correlation); it tapers to zero at a turning point so consecutive legs meet."""
    raw_s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(points, axis=0).T))]
    p, s = _resample(points, step)
    if len(p) < 8:
        return p, s, np.full(len(p), labels[0], np.int64)
    p = gaussian_filter1d(p, 2.5 / step, axis=0, mode="nearest")  # corners become curves of metres
    tang = np.gradient(p, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tang[:, 1], tang[:, 0]], 1)
    wander = gaussian_filter1d(rng.normal(size=len(p)), 20.0 / step, mode="nearest")
    wander *= 0.3 * max_offset / max(float(np.std(wander)), 1e-9)
    offset = np.clip(side + wander, -max_offset, max_offset)
    L = s[-1]
    if taper_start:
        offset *= np.clip(s / 6.0, 0.0, 1.0)
    if taper_end:
        offset *= np.clip((L - s) / 6.0, 0.0, 1.0)
    p = p + offset[:, None] * normal
    p = gaussian_filter1d(p, 1.0 / step, axis=0, mode="nearest")  # an offset tightens inner curves
    p2, s2 = _resample(p, step)
    # Edge labels: map arc length proportionally back onto the raw polyline.
    frac = s2 / max(s2[-1], 1e-9)
    idx = np.clip(np.searchsorted(raw_s, frac * raw_s[-1]), 0, len(raw_s) - 1)
    return p2, s2, labels[idx]


def speed_profile(xy: F64, s: F64, cruise: float, a_lat: float, accel: float, stops: NDArray[np.bool_],
                  rng: np.random.Generator, stop_at_end: bool = False) -> F64:
    """Speed (k,) along the path: curvature limit, slow cruise variation, stops (v = 0 where `stops`,
    at the start and optionally at the end), then forward/backward passes so |dv/dt| <= accel."""
    n = len(s)
    ds = float(s[1] - s[0]) if n > 1 else 1.0
    d1 = np.gradient(xy, ds, axis=0)
    d2 = np.gradient(d1, ds, axis=0)
    kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-9)
    kappa = gaussian_filter1d(kappa, 0.5 / ds, mode="nearest")
    wander = gaussian_filter1d(rng.normal(size=n), 15.0 / ds, mode="nearest")
    vary = 1.0 + 0.08 * wander / max(float(np.std(wander)), 1e-9)
    v = np.minimum(cruise * np.clip(vary, 0.8, 1.2), np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    v = np.maximum(v, 0.15)
    v[stops] = 0.0
    v[0] = 0.0
    if stop_at_end:
        v[-1] = 0.0
    for i in range(1, n):  # accelerate
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel * ds))
    for i in range(n - 2, -1, -1):  # decelerate
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * accel * ds))
    return v


def time_parameterise(s: F64, v: F64, dwell: F64) -> tuple[F64, F64]:
    """Knots (t (K,), s (K,)) of s(t), t increasing: dt = ds / mean speed; a point with dwell > 0
    gets two knots (arrival, departure) so the robot stands there for that long."""
    ds = np.diff(s)
    vm = 0.5 * (v[1:] + v[:-1])
    dt = ds / np.maximum(vm, 1e-3)
    t = np.r_[0.0, np.cumsum(dt)]
    # Insert pauses: knot pairs (t, s) and (t + dwell, s).
    pause = np.r_[0.0, np.cumsum(dwell)][:-1]  # cumulative pause before each point
    t = t + pause
    tk = [t]
    sk = [s]
    has = dwell > 0
    tk.append(t[has] + dwell[has])
    sk.append(s[has])
    T = np.concatenate(tk)
    S = np.concatenate(sk)
    order = np.lexsort((S, T))
    return T[order], S[order]


def body_orientation(heading: F64, normal: F64, pitch_dyn: F64, roll_dyn: F64) -> F64:
    """(M, 3, 3) R_map_base: x along the heading in the terrain's tangent plane, z on the terrain
    normal (M, 3), then the Segway's own pitch (about y, REP-103: positive = nose down) and roll."""
    t = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], 1)
    x = t - np.sum(t * normal, axis=1, keepdims=True) * normal
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(normal, x)
    R0 = np.stack([x, y, normal], axis=2)
    cp, sp = np.cos(pitch_dyn), np.sin(pitch_dyn)
    cr, sr = np.cos(roll_dyn), np.sin(roll_dyn)
    Ry = np.zeros((len(heading), 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, 1.0, -sp, cp
    Rx = np.zeros((len(heading), 3, 3))
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1.0, cr, -sr, sr, cr
    return R0 @ Ry @ Rx


def _oscillation(n: int, dt: float, sigma: float, freq_hz: float, rng: np.random.Generator) -> F64:
    """Zero-mean wobble of std `sigma`: white noise through a resonant 2-pole filter at `freq_hz`
    (a balancing Segway rocks at about a hertz)."""
    rho = np.exp(-2 * np.pi * freq_hz * 0.35 * dt)
    a = [1.0, -2 * rho * np.cos(2 * np.pi * freq_hz * dt), rho * rho]
    x = lfilter([1.0], a, rng.normal(size=n + 500))[500:]  # 500 samples of warm-up
    sd = float(np.std(x))
    return x * (sigma / sd) if sd > 0 else x


def make_trajectory(route: Route, height: Callable[[F64], F64], normal: Callable[[F64], F64],
                    cruise: float, a_lat: float, accel: float, stop_probability: float,
                    stop_duration: tuple[float, float], max_offset: float, body_height: float,
                    rng: np.random.Generator, rate_hz: float = 100.0, start_pause_s: float = 2.0,
                    turn_rate: float = 0.9) -> Trajectory:
    """The 100 Hz ground-truth trajectory of a route (REP-103 `map`).

    Each leg (between dead-end reversals) is smoothed, offset and time-parameterised; between
    legs the robot stands and turns in place (a Segway can), peaking at `turn_rate` rad/s."""
    side = rng.uniform(-0.7, 0.7) * max_offset  # the side of the path this driver keeps to
    legs = route.legs()
    pieces: list[dict[str, Any]] = []  # per leg: arrays, then its timeline (t0, s0, turn)
    for k, (a, b) in enumerate(legs):
        xy, s, edge = smooth_leg(route.points[a:b], route.edge_of_point[a:b], side, max_offset,
                                 taper_start=k > 0, taper_end=k < len(legs) - 1, rng=rng)
        if pieces:  # meet the previous leg exactly (smoothing leaves centimetres)
            gap = pieces[-1]["xy"][-1] - xy[0]
            xy = xy + gap[None] * np.exp(-s / 2.0)[:, None]
        # Stops at path nodes (where the edge label changes) with some probability.
        change = np.flatnonzero(np.diff(edge) != 0) + 1
        stops = np.zeros(len(s), bool)
        dwell = np.zeros(len(s))
        for i in change.tolist():
            if rng.random() < stop_probability:
                stops[i] = True
                dwell[i] = rng.uniform(*stop_duration)
        if k == 0:
            dwell[0] = start_pause_s
        v = speed_profile(xy, s, cruise, a_lat, accel, stops, rng, stop_at_end=k < len(legs) - 1)
        tk, sk = time_parameterise(s, v, dwell)
        ds = float(s[1] - s[0]) if len(s) > 1 else 1.0
        tang = np.gradient(xy, ds, axis=0) if len(s) > 1 else np.array([[1.0, 0.0]])
        head = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
        pieces.append({"xy": xy, "s": s, "edge": edge, "tk": tk, "sk": sk, "head": head})
    # Timeline: leg, turn in place, leg, ...; headings made continuous across turns.
    t0 = 0.0
    s0 = 0.0
    for k, pc in enumerate(pieces):
        pc["t0"], pc["s0"] = t0, s0
        t0 += pc["tk"][-1]
        s0 += pc["s"][-1]
        if k + 1 < len(pieces):
            nxt = pieces[k + 1]
            delta = float((nxt["head"][0] - pc["head"][-1] + np.pi) % (2 * np.pi) - np.pi)
            nxt["head"] = nxt["head"] + (pc["head"][-1] + delta - nxt["head"][0])
            pc["turn"] = (delta, abs(delta) * np.pi / (2 * turn_rate) + 0.5)
            t0 += pc["turn"][1]
    t = np.arange(0.0, t0, 1.0 / rate_hz)
    px, py, heading, s_glob = (np.zeros(len(t)) for _ in range(4))
    edge_t = np.zeros(len(t), np.int64)
    for pc in pieces:
        m = (t >= pc["t0"]) & (t < pc["t0"] + pc["tk"][-1])
        st = np.interp(t[m] - pc["t0"], pc["tk"], pc["sk"])
        px[m] = np.interp(st, pc["s"], pc["xy"][:, 0])
        py[m] = np.interp(st, pc["s"], pc["xy"][:, 1])
        heading[m] = np.interp(st, pc["s"], pc["head"])
        s_glob[m] = pc["s0"] + st
        idx = np.clip(np.rint(np.interp(st, pc["s"], np.arange(len(pc["s"])))).astype(int), 0, len(pc["s"]) - 1)
        edge_t[m] = pc["edge"][idx]
        if "turn" in pc:
            delta, dur = pc["turn"]
            ts = pc["t0"] + pc["tk"][-1]
            m = (t >= ts) & (t < ts + dur)
            tau = np.clip((t[m] - ts - 0.25) / (dur - 0.5), 0.0, 1.0)
            px[m], py[m] = pc["xy"][-1]
            heading[m] = pc["head"][-1] + delta * (1 - np.cos(np.pi * tau)) / 2
            s_glob[m] = pc["s0"] + pc["s"][-1]
            edge_t[m] = pc["edge"][-1]
    speed = np.gradient(s_glob, 1.0 / rate_hz)
    acc = gaussian_filter1d(np.gradient(speed, 1.0 / rate_hz), 0.15 * rate_hz, mode="nearest")
    pxy = np.stack([px, py], 1)
    n_t = normal(pxy)
    z = height(pxy) + body_height
    # Segway: leans forward to accelerate (pitch ~ atan(a / g)) and wobbles while balancing;
    # standing still it rocks less than driving over paving joints.
    dtt = 1.0 / rate_hz
    moving = 0.3 + 0.7 * gaussian_filter1d((speed > 0.05).astype(float), 0.3 * rate_hz, mode="nearest")
    pitch = np.arctan(acc / 9.81) + moving * _oscillation(len(t), dtt, np.deg2rad(0.6), 0.7, rng)
    roll = moving * _oscillation(len(t), dtt, np.deg2rad(0.4), 1.1, rng)
    R = body_orientation(heading, n_t, pitch, roll)
    T = make_transform(R, np.stack([px, py, z], 1))
    dist = np.r_[0.0, np.cumsum(np.hypot(np.diff(px), np.diff(py)))]
    return Trajectory(t_s=t, T_map_base=T, speed=speed, edge=edge_t, distance=dist)
