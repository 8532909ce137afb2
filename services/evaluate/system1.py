"""System 1's accuracy by the paper's protocol (DESIGN §7 evaluate): Table I and Fig. 4.

Pure: arrays in, JSON-ready figures out (no files, no model). `hyloc evaluate system1` feeds it the
predictions of a trained model on the test sessions; the bench's Scan Context peer goes through the same
function, so both are scored on the same frames in the same way.

- Errors per frame: translation = 3D position error (m); rotation = the angle of R_predᵀ R_true (deg).
- Table I, per test session and overall: median and mean of both, the share of frames within 5 m, frames.
- Fig. 4: uncertainty magnitude = L2 norm of the predicted x, y, z variances (m²), in 10 bins of width 5 from
  0 to 50 plus one bin >= 50: per bin the share of predictions and the mean / median translation error.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.geometry import quat_to_matrix, rotation_angle

F64 = NDArray[np.float64]

#: Fig. 4's bin edges of the uncertainty magnitude (m²): [0, 5), [5, 10), ..., [45, 50), [50, inf)
BIN_EDGES = (*range(0, 55, 5), float("inf"))
WITHIN_M = 5.0


def frame_errors(position: F64, quaternion: F64, T_true: F64) -> tuple[F64, F64]:
    """Translation error (N,) m and rotation error (N,) deg of predictions position (N, 3) and quaternion
    (N, 4) x, y, z, w (normalised here) against ground truth T_true (N, 4, 4), all in `map`."""
    p = np.asarray(position, np.float64).reshape(-1, 3)
    q = np.asarray(quaternion, np.float64).reshape(-1, 4)
    T = np.asarray(T_true, np.float64).reshape(-1, 4, 4)
    if not (len(p) == len(q) == len(T)):
        raise ValueError(f"frame_errors: expected as many positions, quaternions and poses, found "
                         f"{len(p)}, {len(q)}, {len(T)}")
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    trans = np.linalg.norm(p - T[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(quat_to_matrix(q), T[:, :3, :3]))
    return trans, np.asarray(rot, np.float64).reshape(-1)


def error_stats(trans: F64, rot: F64) -> dict[str, Any]:
    """Table I's columns for one set of frames (DESIGN §8 table1.json keys)."""
    if len(trans) == 0:
        return {"median_trans_m": None, "median_rot_deg": None, "mean_trans_m": None, "mean_rot_deg": None,
                "within_5m": None, "frames": 0}
    return {"median_trans_m": float(np.median(trans)), "median_rot_deg": float(np.median(rot)),
            "mean_trans_m": float(np.mean(trans)), "mean_rot_deg": float(np.mean(rot)),
            "within_5m": float(np.mean(trans < WITHIN_M)), "frames": len(trans)}


def uncertainty_bins(trans: F64, variance: F64) -> list[dict[str, Any]]:
    """Fig. 4: per bin of ‖(σ²x, σ²y, σ²z)‖₂ the share of predictions and mean / median translation error."""
    mag = np.linalg.norm(np.asarray(variance, np.float64).reshape(-1, 3), axis=1)
    out = []
    for lo, hi in itertools.pairwise(BIN_EDGES):
        sel = (mag >= lo) & (mag < hi)
        e = trans[sel]
        out.append({"lo_m2": float(lo), "hi_m2": None if np.isinf(hi) else float(hi), "frames": int(sel.sum()),
                    "share": float(sel.mean()) if len(mag) else 0.0,
                    "mean_trans_m": float(e.mean()) if len(e) else None,
                    "median_trans_m": float(np.median(e)) if len(e) else None})
    return out


def latent_quartiles(trans: F64, latent_variance: F64) -> list[dict[str, Any]]:
    """Fig. 4 by rank: the frames split into quarters by ‖latent σ²xyz‖₂ (the GP's uncertainty about its mean,
    without the learned noise that is the same for every frame), each quarter's range, errors and share within
    5 m. Fixed m² bins say nothing when the noise puts every frame above the last edge; quarters always do."""
    mag = np.linalg.norm(np.asarray(latent_variance, np.float64).reshape(-1, 3), axis=1)
    order = np.argsort(mag, kind="stable")
    out = []
    for part in np.array_split(order, 4):
        if len(part) == 0:
            continue
        e = trans[part]
        out.append({"lo_m2": float(mag[part].min()), "hi_m2": float(mag[part].max()), "frames": len(part),
                    "mean_trans_m": float(e.mean()), "median_trans_m": float(np.median(e)),
                    "within_5m": float(np.mean(e < WITHIN_M))})
    return out


def table1(position: F64, quaternion: F64, T_true: F64, sessions: Sequence[str],
           variance: F64 | None = None, latent_variance: F64 | None = None) -> dict[str, Any]:
    """Table I (and Fig. 4 when the predicted variances (N, 3) are given) as the table1.json document:
    {"sessions": {date: stats}, "overall": stats, "bins": [...], "latent_quartiles": [...]}; sessions (N,)
    names each frame's session; latent_variance (N, 3) m², the GP's latent part of `variance`."""
    trans, rot = frame_errors(position, quaternion, T_true)
    labels = np.asarray(list(sessions))
    if len(labels) != len(trans):
        raise ValueError(f"table1: expected a session per frame ({len(trans)}), found {len(labels)}")
    per = {str(d): error_stats(trans[labels == d], rot[labels == d]) for d in sorted(set(labels.tolist()))}
    return {"sessions": per, "overall": error_stats(trans, rot),
            "bins": uncertainty_bins(trans, variance) if variance is not None else [],
            "latent_quartiles": latent_quartiles(trans, latent_variance) if latent_variance is not None else []}


def table1_markdown(doc: dict[str, Any], title: str = "System 1 (Table I)",
                    paper: dict[str, float] | None = None) -> str:
    """table1.json as Markdown: a row per session and overall (and the paper's overall row when given), then
    Fig. 4's bins."""
    def f(v: Any, fmt: str) -> str:
        return "–" if v is None else format(v, fmt)

    lines = [f"## {title}", "", "| session | frames | median m | median ° | mean m | mean ° | within 5 m |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    rows = [*doc["sessions"].items(), ("overall", doc["overall"])]
    for name, s in rows:
        w = None if s["within_5m"] is None else 100 * s["within_5m"]
        lines.append(f"| {name} | {s['frames']} | {f(s['median_trans_m'], '.2f')} | {f(s['median_rot_deg'], '.2f')} "
                     f"| {f(s['mean_trans_m'], '.2f')} | {f(s['mean_rot_deg'], '.2f')} | {f(w, '.1f')} % |")
    if paper:
        lines.append(f"| paper (NCLT) | – | {paper['median_trans_m']:.2f} | {paper['median_rot_deg']:.2f} "
                     f"| {paper['mean_trans_m']:.2f} | {paper['mean_rot_deg']:.2f} | – |")
    if doc["bins"]:
        lines += ["", "Fig. 4: predictions per uncertainty bin (‖σ²xyz‖₂, m²)", "",
                  "| bin | frames | share | mean m | median m |", "|---|---:|---:|---:|---:|"]
        for b in doc["bins"]:
            name = f"[{b['lo_m2']:g}, {b['hi_m2']:g})" if b["hi_m2"] is not None else f">= {b['lo_m2']:g}"
            lines.append(f"| {name} | {b['frames']} | {100 * b['share']:.1f} % | {f(b['mean_trans_m'], '.2f')} "
                         f"| {f(b['median_trans_m'], '.2f')} |")
    if doc.get("latent_quartiles"):
        lines += ["", "Fig. 4 by rank: quarters of the frames by the GP's latent variance ‖σ²xyz‖₂ (m²)", "",
                  "| quarter | latent σ² m² | frames | mean m | median m | within 5 m |",
                  "|---|---|---:|---:|---:|---:|"]
        for i, b in enumerate(doc["latent_quartiles"], start=1):
            lines.append(f"| {i} | {b['lo_m2']:.3g}–{b['hi_m2']:.3g} | {b['frames']} | {b['mean_trans_m']:.2f} "
                         f"| {b['median_trans_m']:.2f} | {100 * b['within_5m']:.1f} % |")
    return "\n".join(lines) + "\n"


#: The paper's overall Table I row (PAPER_NUMBERS.md), printed beside ours.
PAPER_TABLE1_OVERALL = {"median_trans_m": 2.18, "median_rot_deg": 3.65, "mean_trans_m": 16.55, "mean_rot_deg": 9.99}


def recall_figures(components: Sequence[Sequence[Any]], T_map_base: NDArray[np.float64], sessions: Sequence[str],
                   k: int, within_m: float = WITHIN_M) -> dict[str, Any]:
    """The multimodal System 1's figures (issue 12): per session and overall, the share of frames whose true
    position lies within `within_m` of the heaviest component (recall@1) and of any of the (at most k)
    components (recall@K), the median error of the heaviest and, where it is right, its rotation error."""
    truth = T_map_base[:, :3, 3]
    top = np.array([np.linalg.norm(c[0].position - truth[i]) for i, c in enumerate(components)])
    best = np.array([min(np.linalg.norm(x.position - truth[i]) for x in c) for i, c in enumerate(components)])
    rot = np.degrees(np.asarray(rotation_angle(quat_to_matrix(np.stack([c[0].quaternion for c in components])),
                                               T_map_base[:, :3, :3]), np.float64).reshape(-1))
    n_comp = np.array([len(c) for c in components])
    s = np.asarray(sessions)

    def fig(mask: NDArray[np.bool_]) -> dict[str, Any]:
        right = mask & (top < within_m)
        return {"frames": int(mask.sum()), "recall_at_1": float(np.mean(top[mask] < within_m)),
                "recall_at_k": float(np.mean(best[mask] < within_m)), "median_top_m": float(np.median(top[mask])),
                "median_top_rot_deg_when_right": float(np.median(rot[right])) if right.any() else None,
                "mean_components": float(np.mean(n_comp[mask]))}

    return {"k": int(k), "within_m": within_m, "overall": fig(np.ones(len(s), bool)),
            "sessions": {d: fig(s == d) for d in dict.fromkeys(s.tolist())}}


def recall_markdown(doc: dict[str, Any], gp_within: dict[str, float | None]) -> str:
    """The multimodal section of table1.md: recall@1 and recall@K beside the GP mean's share within 5 m."""
    k = doc["k"]
    lines = ["", f"Multimodal System 1 (up to K = {k} components from the place bank, issue 12): share of frames "
             f"whose true position is within {doc['within_m']:g} m of the heaviest component (recall@1) and of any "
             f"(recall@{k}), beside the GP mean's", "",
             f"| session | frames | GP mean within 5 m | recall@1 | recall@{k} | heaviest: median m | its rotation "
             f"when right, median ° | components |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, f in [*doc["sessions"].items(), ("overall", doc["overall"])]:
        g = gp_within.get(name)
        r = f["median_top_rot_deg_when_right"]
        lines.append(f"| {name} | {f['frames']} | {'–' if g is None else f'{100 * g:.1f} %'} | "
                     f"{100 * f['recall_at_1']:.1f} % | {100 * f['recall_at_k']:.1f} % | {f['median_top_m']:.2f} | "
                     f"{'–' if r is None else f'{r:.2f}'} | {f['mean_components']:.1f} |")
    return "\n".join(lines) + "\n"
