"""An evaluation attempt through the real processes under `--lockstep` equals the in-process attempt (issue 9,
DESIGN §6 and §7).

One Table II attempt of method `gp` on the tiny simulated world, and one with a kidnap, each run twice:
- in process by services.evaluate.attempt.AttemptRunner (what `hyloc evaluate localisation` runs), with a
  predictor and a filter that also keep what they computed (the seed and the estimate of every update);
- through the processes: router, recorder, `hyloc bev`, `hyloc gp serve`, then the attempt's BEV window (the
  k−1 scans before the start: DESIGN §7 "the BEV window before the start is available") replayed into bev
  before mcl exists, then `hyloc mcl --init gp --seed mcl_seed(attempt seed)` and `hyloc replay nclt
  --lockstep --start/--end [--kidnap]` over exactly the attempt's updates.
Per update: the recorded gp/seed equals the in-process prediction, the mcl/pose's status is the same and its
pose within 1 mm and 0.01°, and the attempt's outcome (success, held, updates to success, `localised`, kidnap
detection and re-localisation) is the same.

System 1 here is a tiny model trained for seconds on the attempt's own session (it must be good enough for the
filter to localise, so the comparison covers convergence, `localised` and a kidnap; System 1's accuracy on
unseen sessions is bench/RESULTS.md's business, not this test's).
"""

from __future__ import annotations

import dataclasses
import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import torch

import services.evaluate.attempt as attempt_mod
from common import topics
from common.bus import Bus, BusConfig
from common.geometry import rotation_angle
from common.messages import PoseEstimate, PoseSeed, PoseStamped
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from common.recording import read_recording
from common.splits import load_split, world_id
from services.evaluate.attempt import AttemptRows, AttemptRunner, AttemptSpec, Kidnap, Outcome, mcl_seed, outcome
from services.evaluate.localisation import SessionFrames
from services.gp.dataset import build_frames
from services.gp.serve import SeedFields, SeedPredictor
from services.gp.train import load_model, train
from services.mcl.config import MclConfig
from services.mcl.core import Estimate, NdtMcl
from services.replayer.kidnap import kidnapped_sequence
from tests.mcl_fixtures import SIM_TEST, TinySim, make_tiny_sim, sim_available
from tests.support.procs import Proc, free_port, hyloc, router
from tests.test_gp_serve import model_meta
from tests.test_gp_synth import BEV, tiny_config

torch.set_num_threads(1)  # DESIGN §6: torch and numpy on one thread in both runs (gp serve's default)
pytestmark = [pytest.mark.integration, pytest.mark.skipif(not sim_available(), reason="hyloc sim is not installed")]
SESSION = SIM_TEST[0]
POSITION_TOL_M, ROTATION_TOL_DEG = 1e-3, 0.01  # DESIGN §6
SEED_POSITION_TOL_M = 1e-5  # the same BEV through the same model: float32 equality
#: the attempts: a plain gp attempt, and the same start and filter seed kidnapped after it is localised
ATTEMPTS = ("gp", "gp_kidnap")
#: updates of the plain attempt, and the kidnapped one's jump (it runs twice as many)
KIDNAP_AFTER = 36
#: candidate start frames: the attempt compared starts at the first whose in-process run converges in time. Why a
#: choice: System 1 is trained in the fixture and CPUs' float32 kernels train it slightly differently, so one start
#: is declared `localised` after 12-16 updates on an Intel Xeon, after 36 on one AMD EPYC and 53 on another
STARTS = (40, 80, 120, 60, 100)
#: mcl node settings: generous waits so a loaded machine cannot pair a scan with another seed (exact pairing)
NODE_CONFIG = {"seed_wait_s": 5.0, "odom_wait_s": 5.0}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


@pytest.fixture(scope="module")
def model(tiny: TinySim, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny System 1 trained 10 + 4 epochs on the test session's BEVs (about 10 s on one thread)."""
    wid = world_id(tiny.root, load_split(tiny.split))
    frames = build_frames(tiny.root, [SESSION], BEV, wid)
    out = tmp_path_factory.mktemp("attempt_lockstep") / "tiny_gp.pt"
    cfg = tiny_config(max_rotation_deg=0.0, stage1={"epochs": 10, "lr": 3e-3}, stage2={"epochs": 4, "lr": 2e-2})
    train(frames, cfg, out, model_meta(wid, BEV), progress=False)
    return out


class KeepingPredictor(SeedPredictor):
    """System 1 as the attempt runs it, keeping every seed it predicted (source stamp -> seed)."""

    def __init__(self, net: Any, meta: dict[str, Any], name: str) -> None:
        super().__init__(net, meta, name)
        self.seeds: dict[int, SeedFields] = {}

    def predict(self, image: Any, **kw: Any) -> SeedFields:
        f = super().predict(image, **kw)
        self.seeds[f.source_stamp_ns] = f
        return f


class KeepingMcl(NdtMcl):
    """The filter as the attempt runs it, keeping every estimate (scan stamp -> estimate)."""

    estimates: ClassVar[dict[int, Estimate]] = {}

    def update(self, points_base: Any, stamp_ns: int, T_odom_base: Any, prior: Any = None) -> Estimate:
        est = super().update(points_base, stamp_ns, T_odom_base, prior)
        KeepingMcl.estimates[int(stamp_ns)] = est
        return est


@dataclass
class InProcess:
    rows: AttemptRows
    seeds: dict[int, SeedFields]
    estimates: dict[int, Estimate]
    stamps: list[int]  # the played stamp of each update


def run_in_process(tiny: TinySim, model: Path, spec: AttemptSpec, max_updates: int) -> InProcess:
    net, meta = load_model(model)
    predictor = KeepingPredictor(net, meta, str(model))
    runner = AttemptRunner(NdtMap.load(tiny.map_path), MclConfig(), predictor, BEV)
    KeepingMcl.estimates = {}
    with pytest.MonkeyPatch.context() as mp:  # only to look: the subclass computes what NdtMcl does
        mp.setattr(attempt_mod, "NdtMcl", KeepingMcl)
        rows = runner.run(spec, SessionFrames(str(tiny.root), SESSION), max_updates)
    stamps = sorted(KeepingMcl.estimates)
    assert len(stamps) == len(rows.frame) and sorted(predictor.seeds) == stamps
    return InProcess(rows, predictor.seeds, dict(KeepingMcl.estimates), stamps)


def between(rel_s: np.ndarray, i: int) -> float:
    """A time (s from the first scan) just before scan i: `--start` there starts at scan i, `--end` ends before it."""
    return 0.0 if i <= 0 else float((rel_s[i - 1] + rel_s[i]) / 2)


@dataclass
class OnBus:
    seeds: dict[int, PoseSeed]
    poses: list[PoseEstimate]
    truth: dict[int, np.ndarray]


def run_on_bus(tiny: TinySim, model: Path, spec: AttemptSpec, n_updates: int, work: Path) -> OnBus:
    """The attempt through the processes (module docstring); returns what the recorder captured."""
    session = NcltSession.open(tiny.root, SESSION)
    rel = (session.stamps_ns - session.stamps_ns[0]) / 1e9
    nw = BEV.k - 1
    kid_args: list[str] = []
    jumps: list[tuple[float, float]] = []
    if spec.kidnap is not None:  # the attempt's jump in --kidnap's terms (source seconds)
        jumps = [(between(rel, spec.start + spec.kidnap.after), between(rel, spec.kidnap.to_frame))]
        kid_args = ["--kidnap", f"{jumps[0][0]!r}:{jumps[0][1]!r}"]
    played = kidnapped_sequence(session.stamps_ns, session.T_odom_base, session.T_map_base, at_to_s=jumps)
    prel = (played.stamp_ns - played.stamp_ns[0]) / 1e9  # --start/--end count on the played clock
    end = spec.start + n_updates
    window = ["--start", repr(between(prel, spec.start)), "--end", repr(between(prel, end))]
    if end >= len(prel):
        window = window[:2]
    bev_cfg = work / "bev.json"
    bev_cfg.write_text(json.dumps({"bev": json.loads(BEV.model_dump_json())}))
    mcl_cfg = work / "mcl.json"
    mcl_cfg.write_text(json.dumps(NODE_CONFIG))
    out = work / "attempt.mcap"
    port = free_port()
    r = router(port)
    procs: list[Proc] = []
    try:
        rec = hyloc("record", "-o", str(out), "--keys", "hyloc/*/gp/seed", "hyloc/*/mcl/pose", "hyloc/*/ground_truth",
                    port=port)
        bev = hyloc("bev", "--config", str(bev_cfg), port=port)
        gp = hyloc("gp", "serve", "--model", str(model), "--map", str(tiny.map_path), port=port, name="gp serve")
        procs += [rec, bev, gp]
        rec.wait_for("recorder: recording", timeout=60)
        bev.wait_for("bev: ", timeout=60)
        gp.wait_for("gp serve: model", timeout=120)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            seeds_in = bus.subscribe(bus.key(topics.GP_SEED), capacity=1024)
            time.sleep(0.5)  # the subscription reaches the router before the first seed
            # the BEV window: scans start-k+1 .. start-1 into bev (and gp) before mcl exists, as the attempt's
            # untimed warm-up; the lockstep replay then carries on from the next scan, odometry continuous
            warm = hyloc("replay", "nclt", "--data", str(tiny.root), "--session", SESSION, "--start",
                         repr(between(rel, spec.start - nw)), "--end", repr(between(rel, spec.start)), "--rate",
                         "max", "--no-progress", port=port, name="replay (BEV window)")
            procs.append(warm)
            assert warm.wait(120) == 0, warm.output()
            got = 0
            deadline = time.monotonic() + 60
            while got < nw and time.monotonic() < deadline:
                got += len(seeds_in.drain())
                time.sleep(0.05)
            assert got == nw, f"{got} seeds of the {nw} window scans; gp:\n{gp.output()[-2000:]}"
        mcl = hyloc("mcl", "--map", str(tiny.map_path), "--init", "gp", "--seed", str(mcl_seed(spec.seed)),
                    "--config", str(mcl_cfg), port=port)
        procs.append(mcl)
        mcl.wait_for("mcl: init", timeout=120)
        rep = hyloc("replay", "nclt", "--data", str(tiny.root), "--session", SESSION, *window, *kid_args,
                    "--lockstep", "--lockstep-timeout", "30", "--no-progress", port=port)
        procs.append(rep)
        assert rep.wait(300) == 0, rep.output()
        assert "lockstep timeouts 0" in rep.output(), rep.output()
        time.sleep(0.3)  # the last pose reaches the recorder
        for p in (mcl, gp, bev, rec):
            assert p.stop(signal.SIGINT) == 0, p.output()[-3000:]
        assert " 0 scans without odometry" in mcl.output(), mcl.output()[-3000:]
    finally:
        for p in procs:
            p.kill()
        r.stop()
    msgs = list(read_recording(out))
    seeds = {s.source_stamp_ns: s for s in (PoseSeed.decode(m.payload) for m in msgs if m.key.endswith("/gp/seed"))}
    poses = [PoseEstimate.decode(m.payload) for m in msgs if m.key.endswith("/mcl/pose")]
    truth = {g.stamp_ns: g.T_map_base.matrix() for g in (PoseStamped.decode(m.payload) for m in msgs
                                                         if m.key.endswith("/ground_truth"))}
    return OnBus(seeds, poses, truth)


#: Outcome fields that are CPU seconds (measured, not computed) or a float compared with a tolerance
TIMED = ("cpu_s", "time_s", "time_to_localised_s", "tracking_error_m")


def attempt(name: str, start: int) -> tuple[AttemptSpec, int]:
    """The attempt `name` (ATTEMPTS) from frame `start` and its max_updates."""
    if name == "gp":
        return AttemptSpec(3, SESSION, start, "gp", (9, 3)), KIDNAP_AFTER
    return AttemptSpec(4, SESSION, start, "gp", (9, 3), Kidnap(after=KIDNAP_AFTER, to_frame=220)), 2 * KIDNAP_AFTER


def converging_attempt(tiny: TinySim, model: Path, name: str) -> tuple[AttemptSpec, int, InProcess, Outcome]:
    """The attempt `name` from the first of STARTS whose in-process run succeeds and is declared `localised` (and,
    kidnapped, is localised at the jump, detects it and re-localises), so that the comparison covers convergence,
    `localised` and the kidnap; its spec, max_updates, in-process run and outcome. Fails when no start does."""
    tried = []
    for start in STARTS:
        spec, max_updates = attempt(name, start)
        ref = run_in_process(tiny, model, spec, max_updates)
        want = outcome(ref.rows)
        kidnap_ok = spec.kidnap is None or bool(want.localised_at_kidnap and want.detected
                                                and want.updates_to_relocalise is not None)
        if want.success and want.localised and kidnap_ok:
            return spec, max_updates, ref, want
        tried.append(want)
    pytest.fail(f"no start of {STARTS} converges in time: {tried}")


@pytest.mark.parametrize("name", ATTEMPTS)
def test_the_attempt_through_the_processes_equals_the_in_process_one(tiny: TinySim, model: Path, tmp_path: Path,
                                                                     name: str) -> None:
    spec, max_updates, ref, want = converging_attempt(tiny, model, name)
    bus = run_on_bus(tiny, model, spec, len(ref.stamps), tmp_path)
    assert [p.source_stamp_ns for p in bus.poses] == ref.stamps  # one pose per update, in order, none lost
    for i, t in enumerate(ref.stamps):
        s, f = bus.seeds[t], ref.seeds[t]
        np.testing.assert_allclose(s.position, f.position, rtol=0, atol=SEED_POSITION_TOL_M, err_msg=f"update {i}")
        np.testing.assert_allclose(s.position_cov, f.position_cov, rtol=1e-5, atol=1e-9, err_msg=f"update {i}")
        np.testing.assert_allclose(s.quaternion, f.quaternion, rtol=0, atol=1e-6, err_msg=f"update {i}")
        np.testing.assert_array_equal(s.orientation_cov, f.orientation_cov, err_msg=f"update {i}")
        p, e = bus.poses[i], ref.estimates[t]
        assert p.status == e.status, f"update {i}: {p.status} on the bus, {e.status} in process"
        assert p.n_particles == e.n_particles, f"update {i}"
        if e.T_map_base is None:
            assert p.T_map_base is None, f"update {i}"
            continue
        assert p.T_map_base is not None, f"update {i}"
        T = p.T_map_base.matrix()
        dp = float(np.linalg.norm(T[:3, 3] - e.T_map_base[:3, 3]))
        dr = float(np.degrees(rotation_angle(T[:3, :3], e.T_map_base[:3, :3])))
        assert dp < POSITION_TOL_M and dr < ROTATION_TOL_DEG, f"update {i} ({e.status}): {dp:.2e} m, {dr:.2e}°"

    # the attempt's figures from what the recorder captured: the published estimates against the replayed truth
    err = np.array([np.inf if p.T_map_base is None else
                    float(np.linalg.norm(p.T_map_base.matrix()[:3, 3] - bus.truth[p.source_stamp_ns][:3, 3]))
                    for p in bus.poses])
    got = outcome(AttemptRows(spec, err, tuple(p.status for p in bus.poses), np.zeros(len(err)), ref.rows.frame,
                              max_updates))
    a, b = dataclasses.asdict(got), dataclasses.asdict(want)
    assert {k: v for k, v in a.items() if k not in TIMED} == {k: v for k, v in b.items() if k not in TIMED}
    assert (a["tracking_error_m"] is None) == (b["tracking_error_m"] is None)
    if b["tracking_error_m"] is not None:
        assert abs(a["tracking_error_m"] - b["tracking_error_m"]) < POSITION_TOL_M


def test_mcl_seed_gives_the_attempts_filter_generator() -> None:
    """`hyloc mcl --seed mcl_seed(s)` draws what the attempt's own generator draws (attempt 0 included)."""
    for s in [(9, 3), (9, 0), (0, 0), (2**32 - 1, 7)]:
        a = np.random.default_rng(np.random.SeedSequence(list(s))).random(8)
        assert np.array_equal(np.random.default_rng(mcl_seed(s)).random(8), a), s
    assert mcl_seed((9, 3)) != mcl_seed((9, 4))
