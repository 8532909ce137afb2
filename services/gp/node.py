"""GP node (`hyloc gp serve`): bev in, gp/seed out (DESIGN §4, §6, §7 gp).

One PoseSeed per BevImage, with source_stamp_ns = the BEV's (the scan it was computed from), so mcl
pairs seeds with scans by stamp. latency_ms is the compute time of the prediction (crop + network +
GP, batch 1) on this process's torch threads (1 by default: the evaluation's CPU-time figure).
A payload that does not decode is counted by the typed subscription; a BEV of another geometry than
the model's is refused, logged (rate-limited) and counted; either way the node goes on.
The model is loaded and checked (corrupt file, stage, world of --map) before the bus opens.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from common import topics
from common.bus import Bus, BusConfig
from common.errors import ModelError
from common.log import get_logger
from common.messages import BevImage
from common.ndt_map import NdtMap
from services.gp.multimodal import PlaceBank, load_model_and_bank
from services.gp.serve import GpServeConfig, SeedPredictor

log = get_logger("gp")
#: log a refused BEV the first time and then every this many
REFUSED_LOG_EVERY = 100
TIMING_WINDOW = 10_000  # latencies kept for the summary median (issue 11: bounded)


def serves_multimodal(cfg: GpServeConfig, bank: PlaceBank | None) -> bool:
    """cfg.multimodal, or where it is null (the default) whether the model's place bank can verify its places:
    verified multimodal seeds beat the GP's prediction alone on every world measured (bench/RESULTS.md), an
    unverified bank's only where places repeat."""
    if cfg.multimodal is not None:
        return cfg.multimodal
    return bank is not None and bank.polar is not None


def load_predictor(cfg: GpServeConfig) -> SeedPredictor:
    """The model of cfg.model as a SeedPredictor, checked against cfg.map's world (ModelError/MapError)."""
    net, meta, bank = load_model_and_bank(cfg.model)
    multimodal = serves_multimodal(cfg, bank)
    pred = SeedPredictor(net, meta, cfg.model, cfg.orientation_var_rad2, cfg.components if multimodal else None,
                         bank if multimodal else None, turned_choice=cfg.turned_choice)
    if cfg.map:
        pred.require_world(NdtMap.load(cfg.map).world_id, f"map {cfg.map}")
    return pred


class GpNode:
    def __init__(self, bus: Bus, cfg: GpServeConfig, predictor: SeedPredictor) -> None:
        self.bus, self.cfg, self.predictor = bus, cfg, predictor
        self.seeds = 0
        self.refused = 0
        # the newest TIMING_WINDOW latencies only (for the exit median): a list grew by one per BEV forever
        self.latency_ms: deque[float] = deque(maxlen=TIMING_WINDOW)
        self.bevs = bus.subscribe_typed(bus.key(topics.BEV), BevImage, capacity=cfg.queue)
        # BLOCK: under load a DROP seed was lost silently on the way to a busy mcl (issue 11, test_load)
        self.pub = bus.publisher(bus.key(topics.GP_SEED), block=True)

    def process(self, bev: BevImage) -> bool:
        """One BEV -> one published seed; False (counted, logged) when the model refuses the BEV."""
        t0 = time.perf_counter()
        try:
            fields = self.predictor.predict_bev(bev)
        except ModelError as e:
            self.refused += 1
            self.bus.stats.count_bad()
            if self.refused % REFUSED_LOG_EVERY == 1:
                log.error("%s (%d refused so far)", e, self.refused)
            return False
        ms = 1e3 * (time.perf_counter() - t0)
        self.latency_ms.append(ms)
        self.pub.publish(fields.message(ms))
        self.seeds += 1
        return True

    def run(self) -> None:
        while not self.bus.stop.is_set():
            got = self.bevs.get(timeout=0.1)
            if got is not None:
                self.process(got[0])

    def summary(self) -> str:
        ms = f", latency median {np.median(self.latency_ms):.2f} ms" if self.latency_ms else ""
        return (self.bus.stats.summary("gp serve") + "; "
                f"{self.seeds} seeds, {self.refused} BEVs refused{ms}")


def warm_up(predictor: SeedPredictor) -> None:
    """One prediction on an empty BEV, so the first real one is not slowed by first-call setup."""
    g = predictor.geometry
    predictor.predict(np.zeros((g.pixels, g.pixels), np.uint8), resolution_m=g.resolution_m, size_m=g.size_m,
                      z_min_m=g.z_min_m, z_max_m=g.z_max_m, source_stamp_ns=0)


def seed_kind(predictor: SeedPredictor) -> str:
    """What seeds this predictor serves, for the start line: a user should see it without reading the config."""
    if predictor.bank is None:
        return "seeds: the GP's prediction"
    how = "verified" if predictor.polar_grid is not None else "unverified"
    places = predictor.bank.map_places
    also = ("" if places is None or predictor.polar_grid is None or predictor.multimodal is None
            or not predictor.multimodal.map_places else f" and {len(places)} map places")
    return f"seeds: multimodal, {how}, from a place bank of {len(predictor.bank)} frames{also}"


def run_gp_serve(cfg: GpServeConfig, bus_cfg: BusConfig) -> int:
    torch.set_num_threads(cfg.threads)
    # numpy's BLAS too (the map places' matmuls): its default pool spins beside the bus's threads
    threadpool_limits(cfg.threads, user_api="blas")
    predictor = load_predictor(cfg)  # refuse a bad model before joining the bus
    if not predictor.complete:
        log.warning("%s: the checkpoint's training did not complete (serving it anyway)", cfg.model)
    warm_up(predictor)
    with Bus("gp", bus_cfg) as bus:
        node = GpNode(bus, cfg, predictor)
        print(f"gp serve: model {cfg.model} (world {predictor.world_id}, crop {predictor.crop_px} px of "
              f"{predictor.geometry.describe()}), {seed_kind(predictor)}, {cfg.threads} thread(s)"
              f"{f', map {cfg.map} checked' if cfg.map else ''}; in {bus.key(topics.BEV)}; "
              f"out {bus.key(topics.GP_SEED)} ({bus.endpoints()})", flush=True)
        try:
            node.run()
        finally:
            print(node.summary(), flush=True)
    return 0
