r"""Map places, a probe: can System 1 propose streets no training session drove from the NDT map itself?

    .venv/bin/python bench/map_places.py --data DIR --map MAP --model MODEL --attempts OUT/attempts.jsonl \
        [--spacing-m 3] [--json]

Why: 11.7 % of the campus attempts never pass a place the training drove, and no method succeeds on them, yet
System 2 succeeds on every one of the tenth session's 13 failed campus attempts when seeded 3 m from the truth:
the map saw those streets from the streets beside them. A place bank holds only training frames, so every
candidate System 1 verifies there is a look-alike hundreds of metres off. This probe renders BEVs from the map
(its cells' means and tops, mean z + √3 σ_z, through the live renderer services/bev/render.py) at positions on
the map's open ground and compares their polar descriptors (services/gp/polar.py) with the live BEV's, on the
frames of the run's failed attempts (every 20th scan of the first 41 of each; kidnaps left out), and on as many
successful ones for contrast:
1. at the truth: the map render's match distance against the best of 30 map renders at bank positions > 20 m
   away and against the best bank frame (all of them, exhaustively);
2. retrieval: map places `--spacing-m` apart on the open ground, at least 4 m from every bank frame
   (services/gp/map_places.py, which says how the ground is found): by ring key (the 50 nearest, as the bank is
   queried), is one within 3 m of the truth among them; by MapPlaces.search (every place at half resolution,
   the 20 best again at full: what System 1 does), is the best one within 3 m, and does it match better than
   the bank's best ring-key candidate?
Prints one line per frame and the shares; the JSON object last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.attempt_coverage import read_outcomes
from common.cli_support import run_main
from common.ndt_map import NdtMap
from services.bev.config import BevConfig
from services.gp.map_places import GpPlacesConfig, MapPlaces, MapRenderer, place_positions
from services.gp.polar import best_matches


def frames_of(attempts: list[dict[str, Any]], per: int = 41, every: int = 20) -> list[tuple[dict[str, Any], int]]:
    """(attempt, session frame) of every `every`-th scan of each attempt's first `per`."""
    return [(a, a["start"] + k) for a in attempts for k in range(0, per, every)]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="NCLT root of the run")
    ap.add_argument("--map", required=True, help="the run's NDT map")
    ap.add_argument("--model", required=True, help="the run's model, with a place bank holding polar descriptors")
    ap.add_argument("--attempts", required=True, help="the run's attempts.jsonl")
    ap.add_argument("--spacing-m", type=float, default=3.0, help="map places this far apart (default 3)")
    ap.add_argument("--ground-fill-m", type=float, default=GpPlacesConfig().ground_fill_m,
                    help="flat ground under each render out to this range (default: hyloc gp places')")
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed last)")
    args = ap.parse_args(argv)
    from services.bev.core import BevAccumulator
    from services.evaluate.localisation import SessionFrames
    from services.gp.multimodal import load_model_and_bank, ring_keys

    _, meta, bank = load_model_and_bank(args.model)
    if bank is None or bank.polar is None:
        raise SystemExit(f"{args.model}: no place bank with polar descriptors (hyloc gp bank adds one)")
    bev = BevConfig.model_validate(meta["bev_config"])
    grid = bank.polar_grid(round(bev.size_m / bev.resolution_m), bev.resolution_m)
    assert grid is not None
    ndt_map = NdtMap.load(args.map)
    t0 = time.perf_counter()
    places, h = place_positions(ndt_map, bank.positions, args.spacing_m, 4.0)
    render = MapRenderer(ndt_map, bev, grid, args.ground_fill_m, h)
    polar = render.polar(places)
    ring_tree, searched = cKDTree(ring_keys(polar)), MapPlaces(places, polar)
    build_s = time.perf_counter() - t0
    print(f"{len(places)} map places ({args.spacing_m:g} m apart, >= 4 m from the bank's {len(bank)} frames, base "
          f"{h:.2f} m over the ground) rendered in {build_s:.0f} s", flush=True)
    rows = [r for r in read_outcomes(Path(args.attempts)) if not r.get("kidnapped")]
    failed = [r for r in rows if not r["success"]]
    groups = {"failed": failed, "succeeded": [r for r in rows if r["success"]][: max(len(failed), 1)]}
    rng = np.random.default_rng(0)
    doc: dict[str, Any] = {"map_places": len(places), "spacing_m": args.spacing_m, "build_s": round(build_s, 1),
                           "groups": {}}
    sessions: dict[str, Any] = {}
    for name, group in groups.items():
        res: dict[str, list[Any]] = {k: [] for k in ("truth", "others", "bank", "in50", "best_near", "beats")}
        for a, frame in frames_of(group):
            fr = sessions.setdefault(a["session"], SessionFrames(args.data, a["session"]))
            acc = BevAccumulator(bev)
            for k in range(frame - bev.k + 1, frame + 1):
                img = acc.update(int(fr.stamps_ns[k]), fr.points(k), fr.T_odom_base[k]).image
            q = grid.descriptors(img)
            G = fr.T_map_base[frame]
            at = G[:3, 3]
            truth = best_matches(q, render.polar(at[None]))[0][0]
            far = np.flatnonzero(np.linalg.norm(bank.positions[:, :2] - at[:2], axis=1) > 20.0)
            others = best_matches(q, render.polar(bank.positions[rng.choice(far, 30, replace=False)]))[0].min()
            best_bank = best_matches(q, bank.polar)[0].min()
            idx = np.atleast_1d(ring_tree.query(ring_keys(q), k=50)[1])
            in50 = bool((np.linalg.norm(places[idx, :2] - at[:2], axis=1) < 3).any())
            s_idx, s_match, _ = searched.search(q, 20)  # what System 1 does: every place, coarse then fine
            best_off = float(np.linalg.norm(places[s_idx[0], :2] - at[:2]))
            ring_bank = bank.verify(q, bank.ring_nearest(q, 50))[0].min()
            for key, v in (("truth", truth), ("others", others), ("bank", best_bank), ("in50", in50),
                           ("best_near", best_off < 3), ("beats", bool(s_match[0] < ring_bank))):
                res[key].append(float(v) if not isinstance(v, bool) else v)
            print(f"{name} attempt {a['index']} frame {frame}: map at the truth {truth:.3f}, best map render "
                  f"elsewhere {others:.3f}, best bank frame {best_bank:.3f} | ring-key map places: one within 3 m "
                  f"{in50} | searched: best {best_off:.0f} m off ({s_match[0]:.3f}; the bank's ring-key best "
                  f"{ring_bank:.3f})",
                  flush=True)
        n = len(res["truth"])
        share = {"truth_beats_elsewhere": float(np.mean(np.less(res["truth"], res["others"]))),
                 "truth_beats_bank": float(np.mean(np.less(res["truth"], res["bank"]))),
                 "ring_key_has_place_within_3m": float(np.mean(res["in50"])),
                 "searched_best_within_3m": float(np.mean(res["best_near"])),
                 "searched_best_beats_bank": float(np.mean(res["beats"]))}
        doc["groups"][name] = {"frames": n, **share,
                               "median_match": {k: float(np.median(res[k])) for k in ("truth", "others", "bank")}}
        print(f"{name}: {n} frames; the map render at the truth beats every render elsewhere in "
              f"{100 * share['truth_beats_elsewhere']:.0f} %, the best bank frame in "
              f"{100 * share['truth_beats_bank']:.0f} %; by ring key a place within 3 m is among the 50 in "
              f"{100 * share['ring_key_has_place_within_3m']:.0f} %; searched (MapPlaces.search), the best is "
              f"within 3 m in {100 * share['searched_best_within_3m']:.0f} %")
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
