"""Make the committed regression recordings through the real services (DESIGN §6).

    python -m tests.support.make_regression [--work DIR]   # rewrites recordings/regression/*

What it writes, beside a sidecar .json per file saying how the file was made:

- `tiny_map.npz`: the NDT map of the `tiny` simulated world (tests.mcl_fixtures.make_tiny_sim: 4 training
  sessions of 300 scans, `hyloc map build`), so the regression test needs no simulator.
- `tiny_pose.mcap`: 4 s of test session 2012-02-12 by `hyloc replay nclt --lockstep` through
  `hyloc mcl --init pose` started at the true pose: tracking (today the filter drops to `lost` on scan 3
  and is `localised` again from scan 6: recorded as it is).
- `tiny_kidnap.mcap`: `fixed` mode fed with seeds (ground truth + 10 m noise: System 1's stand-in, drawn by a
  seeded rng, PoseSeed on gp/seed with source_stamp_ns = the scan's stamp; none for the first SEEDLESS
  scans). The filter starts `initialising`, converges, localises; then the scans jump KIDNAP_SKIP frames
  ahead while odometry stays continuous (re-based at the jump; stamps stay monotonic, shifted), so it goes
  `lost` and re-localises. This script writes the input MCAP itself (common.recording, real message types;
  scans keep 2 of every 3 points to keep the file small; the jump announced in replay/status) and plays it
  by `hyloc replay mcap --lockstep`.

- `tiny_gp_kidnap.mcap` (+ `tiny_gp.pt`, the System 1 model it was made with): System 1 in the loop. A tiny
  GP model trained for seconds on the test session's BEVs (tests.test_gp_synth's tiny network and 40 m BEV;
  committed, about 0.3 MB), and an input MCAP written here of scans and odometry only (thinned near the
  robot: see GP_NEAR_M), planned by the replayer's own kidnap plan (services.replayer.kidnap.play_sequence:
  frames GP_START..GP_START+GP_BEFORE-1, then GP_TARGET..), played by `hyloc replay mcap --lockstep` through
  `hyloc bev`, `hyloc gp serve` and `hyloc mcl --init gp`: the bev images, the seeds and the poses are
  System 1's and System 2's own. Made alone (the committed map kept as it is) by
  `python -m tests.support.make_regression --only tiny_gp_kidnap`.

The committed map and model are kept where the ones this run would write hold the same (the map's cells by
NdtMap.content_sha256; the model when the sidecar says it was trained for this plan and its checksum holds;
`--retrain-model` trains it anyway): after a filter change only the recordings and sidecars change.

Each recording is what `hyloc record` captured while `hyloc mcl` ran: the inputs as received and the outputs
(mcl/pose). tests/integration/test_regression.py replays the inputs through a fresh `hyloc mcl` with the
committed map and compares the poses. Re-run this after an intentional change of the filter (with the
filter's files as committed: the sidecar notes uncommitted changes) and say so in the commit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import topics
from common.geometry import Pose, euler_to_matrix, invert_transform, matrix_to_euler, matrix_to_quat
from common.messages import Odometry, PointCloud, PoseEstimate, PoseSeed, PoseStamped, ReplayStatus
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from common.recording import RecordingWriter, read_recording
from services.mcl.config import MclConfig
from tests.mcl_fixtures import SIM_CONFIG, SIM_TEST, SIM_TRAIN, make_tiny_sim
from tests.support.procs import REPO, free_port, hyloc, router

DIR = REPO / "recordings" / "regression"
MAP = DIR / "tiny_map.npz"
MAP_MAX_BYTES = 1_500_000
COMMAND = "python -m tests.support.make_regression"
SESSION = SIM_TEST[0]
#: Node settings of both the recording run and the regression run: generous waits, so a loaded machine
#: cannot pair a scan with another seed or miss its odometry (the pairing is then exact, DESIGN §6).
NODE_CONFIG = {"seed_wait_s": 2.0, "odom_wait_s": 2.0}
REPLAYED_KEYS = ["hyloc/*/lidar/points", "hyloc/*/odom", "hyloc/*/gp/seed"]

# ------------------------------------------------------------------ the kidnap recording's plan
KIDNAP_FRAMES_BEFORE = 32  # session frames 0..31, then the jump
KIDNAP_SKIP = 108  # frames skipped at the jump (frame 32 -> 140: about 17 m ahead on the route)
KIDNAP_SCANS = 90  # scans in all (the localised flag waits for an exact score and System 1: re-localising takes ~30)
SEEDLESS = 2  # scans without a seed at the start: `initialising`
SEED_RNG = 5  # the seeds' noise
SEED_SIGMA_XY_M, SEED_SIGMA_Z_M, SEED_SIGMA_YAW_RAD = 10.0, 0.5, 0.3
FILTER_RNG = 7
KEEP_POINTS = (2, 3)  # keep 2 of every 3 points of a scan (size; the filter still localises on them)


# ------------------------------------------------------------------ the System 1 in the loop recording's plan
GP_MODEL = DIR / "tiny_gp.pt"
GP_START = 40  # the first session frame played (the BEV window fills from there)
GP_BEFORE = 20  # scans before the jump: frames 40..59 (`localised` from scan 7 on today's filter)
GP_TARGET = 220  # the first frame after it (about 27 m from frame 59 on the route)
GP_SCANS = 46  # scans in all (`lost` 3 scans after the jump, `localised` again 17 after it today)
GP_FILTER_RNG = 11
#: size (the recording and the model under 1.5 MB): points nearer than GP_NEAR_M (horizontally) are 60 % of a
#: scan, mostly ground the NDT cells still get from 1 in GP_NEAR_KEEP of them; farther ones are all kept. A
#: uniform 1 in 3 instead kept the filter `converging` for 50 scans.
GP_NEAR_M, GP_NEAR_KEEP = 8.0, 6
GP_TRAIN = {"stage1": {"epochs": 10, "lr": 3e-3}, "stage2": {"epochs": 4, "lr": 2e-2}, "max_rotation_deg": 0.0}
#: the inputs a regression run replays when System 1 is in the loop: it computes the BEVs and seeds itself
PIPELINE_INPUT_KEYS = ["hyloc/*/lidar/points", "hyloc/*/odom"]


@dataclass(frozen=True)
class Regression:
    """One committed recording: its file, what the regression run starts (mcl flags beyond --map and
    --config) and the statuses it must show in this order (run-length compressed, as a subsequence)."""

    name: str
    covers: tuple[str, ...]

    @property
    def mcap(self) -> Path:
        return DIR / f"{self.name}.mcap"

    @property
    def sidecar(self) -> Path:
        return DIR / f"{self.name}.json"


POSE = Regression("tiny_pose", ("localised",))
KIDNAP = Regression("tiny_kidnap", ("initialising", "converging", "localised", "lost", "localised"))
REGRESSIONS = (POSE, KIDNAP)
#: recordings made through bev + gp serve + mcl (System 1 in the loop), replayed through the same three
GP_KIDNAP = Regression("tiny_gp_kidnap", ("converging", "localised", "lost", "localised"))
PIPELINE_REGRESSIONS = (GP_KIDNAP,)


def sha256_file(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def status_runs(statuses: Sequence[str]) -> list[str]:
    """Run-length compressed statuses: ["a", "a", "b", "a"] -> ["a", "b", "a"]."""
    return [s for i, s in enumerate(statuses) if i == 0 or s != statuses[i - 1]]


def covers_in_order(statuses: Sequence[str], claimed: Sequence[str]) -> bool:
    """Whether `claimed` appears in `statuses`' runs in this order (a subsequence of the runs)."""
    it = iter(status_runs(statuses))
    return all(any(s == c for s in it) for c in claimed)


def recorded_poses(mcap: Path) -> list[PoseEstimate]:
    return [PoseEstimate.decode(m.payload) for m in read_recording(mcap) if m.key.endswith("/" + topics.MCL_POSE)]


def run_through_mcl(replay: Sequence[str], out: Path, mcl_args: Sequence[str], keys: Sequence[str],
                    config: Path, timeout_s: float = 300.0) -> None:
    """Router, `hyloc record -o out --keys keys`, `hyloc mcl --config config mcl_args` and `hyloc replay
    <replay> --lockstep`, on a private port; AssertionError with the output when a process fails."""
    port = free_port()
    r = router(port)
    rec = hyloc("record", "-o", str(out), "--keys", *keys, port=port)
    mcl = hyloc("mcl", "--config", str(config), *mcl_args, port=port)
    try:
        rec.wait_for("recorder: recording")
        mcl.wait_for("mcl: init", timeout=120)
        rep = hyloc("replay", *replay, "--lockstep", "--no-progress", port=port)
        rc = rep.wait(timeout_s)
        assert rc == 0, f"replay exited {rc}:\n{rep.output()}\n--- mcl:\n{mcl.output()}"
        assert "lockstep timeouts 0" in rep.output(), rep.output()
        time.sleep(0.3)  # the last pose reaches the recorder
        assert mcl.stop(signal.SIGINT) == 0, mcl.output()
        assert rec.stop(signal.SIGINT) == 0, rec.output()
    finally:
        mcl.kill()
        rec.kill()
        r.stop()


def write_node_config(path: Path) -> Path:
    path.write_text(json.dumps(NODE_CONFIG) + "\n")
    return path


def run_through_pipeline(replay: Sequence[str], out: Path, mcl_args: Sequence[str], keys: Sequence[str],
                         config: Path, bev_config: Path, model: Path, timeout_s: float = 300.0) -> None:
    """run_through_mcl with System 1 in the loop: also `hyloc bev --config bev_config` and `hyloc gp serve
    --model model --map MAP` between the replayer and `hyloc mcl --config config mcl_args`."""
    port = free_port()
    r = router(port)
    rec = hyloc("record", "-o", str(out), "--keys", *keys, port=port)
    bev = hyloc("bev", "--config", str(bev_config), port=port)
    gp = hyloc("gp", "serve", "--model", str(model), "--map", str(MAP), port=port, name="gp serve")
    mcl = hyloc("mcl", "--config", str(config), *mcl_args, port=port)
    procs = [mcl, gp, bev, rec]
    try:
        rec.wait_for("recorder: recording", timeout=60)
        bev.wait_for("bev: ", timeout=60)
        gp.wait_for("gp serve: model", timeout=120)
        mcl.wait_for("mcl: init", timeout=120)
        # the first scan waits for three processes' first calls (torch, numba): longer than the default 10 s
        # under load; a timeout would let the replayer move on and pair scans by arrival, never by stamp
        rep = hyloc("replay", *replay, "--lockstep", "--lockstep-timeout", "60", "--no-progress", port=port)
        rc = rep.wait(timeout_s)
        assert rc == 0, f"replay exited {rc}:\n{rep.output()}\n--- gp:\n{gp.output()}\n--- mcl:\n{mcl.output()}"
        assert "lockstep timeouts 0" in rep.output(), rep.output()
        time.sleep(0.3)  # the last pose reaches the recorder
        for p in procs:
            assert p.stop(signal.SIGINT) == 0, p.output()
        assert " 0 seeds of another world" in mcl.output(), mcl.output()
    finally:
        for p in procs:
            p.kill()
        r.stop()


def write_bev_config(path: Path, bev_config: dict[str, object]) -> Path:
    """The `hyloc bev --config` file of a BEV geometry (the model's `bev_config`)."""
    path.write_text(json.dumps({"bev": bev_config}) + "\n")
    return path


def provenance(sim_built: bool) -> dict[str, object]:
    """The commit the recordings were made at and uncommitted changes of the code they depend on (the
    simulator's and the map build's only when they ran in this call)."""
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True).stdout.strip()
    paths = ["common", "services/mcl", "services/replayer", "services/recorder"]
    dirty = git("status", "--porcelain", "--", *paths, *(["services/map", "services/sim"] if sim_built else []))
    return {"commit": git("rev-parse", "HEAD"), "uncommitted": dirty.splitlines()}


# ------------------------------------------------------------------ kidnap input

def kidnap_frames() -> list[int]:
    after = KIDNAP_FRAMES_BEFORE + KIDNAP_SKIP
    return list(range(KIDNAP_FRAMES_BEFORE)) + list(range(after, after + KIDNAP_SCANS - KIDNAP_FRAMES_BEFORE))


def write_kidnap_input(session: NcltSession, world_id: str, path: Path) -> dict[str, object]:
    """The kidnap input MCAP: per scan, odometry at its stamp, ground truth, the seed (after SEEDLESS) and
    the scan, in that order (log times 3, 2, 1, 0 ns before the stamp). Returns the plan for the sidecar."""
    frames = kidnap_frames()
    jump = KIDNAP_FRAMES_BEFORE
    # after the jump a frame takes the stamp the frame it replaces would have had: monotonic, no gap
    shift = int(session.stamps_ns[frames[jump]] - session.stamps_ns[frames[jump - 1] + 1])
    rng = np.random.default_rng(SEED_RNG)
    robot = topics.DEFAULT_ROBOT
    sigma = np.array([SEED_SIGMA_XY_M, SEED_SIGMA_XY_M, SEED_SIGMA_Z_M])
    T_odom = session.T_odom_base[frames[0]]
    with RecordingWriter(path, metadata={"made_by": COMMAND, "session": SESSION}) as w:
        for n, k in enumerate(frames):
            t = int(session.stamps_ns[k]) - (shift if n >= jump else 0)
            if n:  # odometry continuous across the jump: the robot did not move as far as the scans say
                prev = frames[n - 1]
                T_odom = T_odom @ (invert_transform(session.T_odom_base[prev]) @ session.T_odom_base[k]
                                   if k == prev + 1 else np.eye(4))
            if n == jump:
                ev = {"type": "kidnap", "from_stamp_ns": int(session.stamps_ns[frames[n - 1]]),
                      "to_stamp_ns": int(session.stamps_ns[k]), "stamp_ns": t}
                st = ReplayStatus(stamp_ns=t, source="mcap", session=SESSION, progress=n / len(frames),
                                  sensor_stamp_ns=t, rate=None, state="playing", messages_published=4 * n,
                                  events=(ev,))
                w.write(topics.key(topics.REPLAY_STATUS, robot), st.encode(), st.encoding(), t - 4)
            msgs: list[tuple[str, int, PointCloud | Odometry | PoseStamped | PoseSeed]] = [
                (topics.ODOM, 3, Odometry(stamp_ns=t, seq=n, T_odom_base=Pose.from_matrix(T_odom),
                                          covariance=None)),
                (topics.GROUND_TRUTH, 2, PoseStamped(stamp_ns=t, seq=n,
                                                     T_map_base=Pose.from_matrix(session.T_map_base[k])))]
            if n >= SEEDLESS:
                G = session.T_map_base[k]
                d = rng.normal(0.0, sigma)
                R = euler_to_matrix(0.0, 0.0, rng.normal(0.0, SEED_SIGMA_YAW_RAD)) @ G[:3, :3]
                msgs.append((topics.GP_SEED, 1, PoseSeed(
                    stamp_ns=t, seq=n - SEEDLESS, source_stamp_ns=t, position=G[:3, 3] + d,
                    position_cov=np.diag(sigma**2), quaternion=matrix_to_quat(R),
                    orientation_cov=np.diag([0.0, 0.0, SEED_SIGMA_YAW_RAD**2]), world_id=world_id)))
            sc = session.scan(k)
            m = np.arange(len(sc.points_base)) % KEEP_POINTS[1] < KEEP_POINTS[0]
            msgs.append((topics.LIDAR_POINTS, 0, PointCloud(stamp_ns=t, seq=n, points=sc.points_base[m],
                                                            intensity=sc.intensity[m], ring=sc.laser_id[m])))
            for suffix, before, msg in msgs:
                w.write(topics.key(suffix, robot), msg.encode(), msg.encoding(), t - before)
    return {"session": SESSION, "frames": f"{frames[0]}..{frames[jump - 1]}, then {frames[jump]}..{frames[-1]}",
            "kidnap_after_scans": jump, "kidnap_skip_frames": KIDNAP_SKIP, "stamp_shift_ns": shift,
            "seedless_scans": SEEDLESS, "seed_rng": SEED_RNG,
            "seed_noise": {"sigma_xy_m": SEED_SIGMA_XY_M, "sigma_z_m": SEED_SIGMA_Z_M,
                           "sigma_yaw_rad": SEED_SIGMA_YAW_RAD},
            "points_kept": f"{KEEP_POINTS[0]} of every {KEEP_POINTS[1]}"}


# ------------------------------------------------------------------ the recordings

def start_pose(session: NcltSession) -> list[float]:
    T = session.T_map_base[0]
    return [*T[:3, 3].tolist(), float(matrix_to_euler(T[:3, :3])[2])]


def make_pose(root: Path, work: Path, common: dict[str, object]) -> None:
    session = NcltSession.open(root, SESSION)
    end_s = 4.0
    mcl_args = ["--init", "pose", "--seed", "3", "--pose", ",".join(repr(v) for v in start_pose(session))]
    replay = ["nclt", "--data", str(root), "--session", SESSION, "--end", str(end_s)]
    keys = ["hyloc/*/lidar/points", "hyloc/*/odom", "hyloc/*/ground_truth", "hyloc/*/mcl/pose"]
    run_through_mcl(replay, POSE.mcap, ["--map", str(MAP), *mcl_args], keys, write_node_config(work / "node.json"))
    finish(POSE, {**common, "mcl_args": mcl_args,
                  "inputs": {"replay": f"hyloc replay nclt --session {SESSION} --end {end_s} (tiny sim)"}})


def make_kidnap(root: Path, work: Path, common: dict[str, object], world_id: str) -> None:
    session = NcltSession.open(root, SESSION)
    inp = work / "kidnap_input.mcap"
    plan = write_kidnap_input(session, world_id, inp)
    mcl_args = ["--init", "fixed", "--seed", str(FILTER_RNG)]
    keys = [*REPLAYED_KEYS, "hyloc/*/ground_truth", "hyloc/*/replay/status", "hyloc/*/mcl/pose"]
    run_through_mcl(["mcap", str(inp)], KIDNAP.mcap, ["--map", str(MAP), *mcl_args], keys,
                    write_node_config(work / "node.json"))
    finish(KIDNAP, {**common, "mcl_args": mcl_args, "inputs": plan})


def write_pipeline_input(session: NcltSession, path: Path) -> dict[str, object]:
    """The System 1 in the loop input MCAP: per scan of the replayer's kidnap plan, odometry at its stamp,
    ground truth and the scan (1 of GP_KEEP_POINTS[1] points), log times 3, 2, 0 ns before the stamp; the
    jump's replay/status event (the replayer's own) before the first scan after it. Returns the plan."""
    from services.replayer.kidnap import Jump, play_sequence

    jump = Jump(GP_START + GP_BEFORE - 1, GP_TARGET)
    plan = play_sequence(session.stamps_ns, session.T_odom_base, session.T_map_base, (jump,))
    robot = topics.DEFAULT_ROBOT
    events = plan.events()
    kept = 0
    with RecordingWriter(path, metadata={"made_by": COMMAND, "session": SESSION}) as w:
        for n, m in enumerate(range(GP_START, GP_START + GP_SCANS)):  # n: scan played, m: its place in the plan
            t = int(plan.stamp_ns[m])
            if n == GP_BEFORE:
                st = ReplayStatus(stamp_ns=t, source="mcap", session=SESSION, progress=n / GP_SCANS,
                                  sensor_stamp_ns=t, rate=None, state="playing", messages_published=3 * n,
                                  events=tuple(events))
                w.write(topics.key(topics.REPLAY_STATUS, robot), st.encode(), st.encoding(), t - 4)
            sc = session.scan(int(plan.scan_index[m]))
            p = sc.points_base
            keep = (np.hypot(p[:, 0], p[:, 1]) >= GP_NEAR_M) | (np.arange(len(p)) % GP_NEAR_KEEP == 0)
            kept += int(keep.sum())
            msgs: list[tuple[str, int, PointCloud | Odometry | PoseStamped]] = [
                (topics.ODOM, 3, Odometry(stamp_ns=t, seq=n, T_odom_base=Pose.from_matrix(plan.T_odom_base[m]),
                                          covariance=None)),
                (topics.GROUND_TRUTH, 2, PoseStamped(stamp_ns=t, seq=n,
                                                     T_map_base=Pose.from_matrix(plan.T_map_base[m]))),
                (topics.LIDAR_POINTS, 0, PointCloud(stamp_ns=t, seq=n, points=sc.points_base[keep],
                                                    intensity=sc.intensity[keep], ring=sc.laser_id[keep]))]
            for suffix, before, msg in msgs:
                w.write(topics.key(suffix, robot), msg.encode(), msg.encoding(), t - before)
    last = GP_TARGET + GP_SCANS - GP_BEFORE - 1
    return {"session": SESSION, "frames": f"{GP_START}..{jump.before}, then {GP_TARGET}..{last}",
            "kidnap_after_scans": GP_BEFORE, "kidnap": events[0], "points_per_scan": kept // GP_SCANS,
            "points_kept": f"all from {GP_NEAR_M} m, 1 of every {GP_NEAR_KEEP} nearer", "odometry": "at scan stamps"}


def train_gp_model(root: Path, world_id: str, out: Path) -> dict[str, object]:
    """The tiny System 1 of the recording: tests.test_gp_synth's tiny network on its 40 m BEV, trained on the
    test session's BEVs (seconds; it must be good enough to seed the filter, not to generalise)."""
    import torch

    from services.gp.dataset import build_frames
    from services.gp.train import train
    from tests.test_gp_serve import model_meta
    from tests.test_gp_synth import BEV, tiny_config

    torch.set_num_threads(1)
    frames = build_frames(root, [SESSION], BEV, world_id)
    train(frames, tiny_config(**GP_TRAIN), out, model_meta(world_id, BEV), progress=False)
    return {"file": out.name, "sha256": sha256_file(out), "world_id": world_id, "bytes": out.stat().st_size,
            "trained_on": f"{SESSION}: {len(frames)} BEVs", "train_config": GP_TRAIN,
            "bev_config": json.loads(BEV.model_dump_json()),
            "made_by": "tests.support.make_regression.train_gp_model (tests.test_gp_synth.tiny_config)"}


def committed_gp_model(world_id: str) -> dict[str, object] | None:
    """The committed model's entry of the last sidecar when it is still the model this plan would train (the
    same world, training and BEV config, the file's checksum): retraining it would only churn the file's
    bytes in git's history. None when it must be trained."""
    from tests.test_gp_synth import BEV

    try:
        model = json.loads(GP_KIDNAP.sidecar.read_text())["model"]
    except (OSError, ValueError, KeyError):
        return None
    same = (model.get("world_id") == world_id and model.get("train_config") == GP_TRAIN
            and model.get("bev_config") == json.loads(BEV.model_dump_json())
            and GP_MODEL.exists() and model.get("sha256") == sha256_file(GP_MODEL))
    return dict(model) if same else None


def make_gp_kidnap(root: Path, work: Path, common: dict[str, object], world_id: str, retrain: bool) -> None:
    """The System 1 in the loop recording (module docstring): its model (the committed one unless it is
    stale or `retrain`), its input, the run."""
    model = None if retrain else committed_gp_model(world_id)
    if model is None:
        model = train_gp_model(root, world_id, GP_MODEL)
    else:
        print(f"kept {GP_MODEL}: trained for this plan already (--retrain-model trains it again)")
    inp = work / "gp_kidnap_input.mcap"
    plan = write_pipeline_input(NcltSession.open(root, SESSION), inp)
    mcl_args = ["--init", "gp", "--seed", str(GP_FILTER_RNG)]
    keys = [*PIPELINE_INPUT_KEYS, "hyloc/*/ground_truth", "hyloc/*/replay/status", "hyloc/*/bev", "hyloc/*/gp/seed",
            "hyloc/*/mcl/pose"]
    bev_cfg = write_bev_config(work / "bev.json", model["bev_config"])  # type: ignore[arg-type]
    run_through_pipeline(["mcap", str(inp)], GP_KIDNAP.mcap, ["--map", str(MAP), *mcl_args], keys,
                         write_node_config(work / "node.json"), bev_cfg, GP_MODEL)
    finish(GP_KIDNAP, {**common, "model": model, "mcl_args": mcl_args, "inputs": plan})
    size = GP_KIDNAP.mcap.stat().st_size + GP_MODEL.stat().st_size
    if size > MAP_MAX_BYTES:
        raise SystemExit(f"{GP_KIDNAP.mcap.name} + {GP_MODEL.name}: {size / 1e6:.2f} MB, over "
                         f"{MAP_MAX_BYTES / 1e6} MB; keep fewer points or scans")


def committed_map_meta() -> dict[str, object]:
    """The committed map's sidecar (SystemExit unless it is the committed map's): for a run that keeps it."""
    meta = json.loads((DIR / "tiny_map.json").read_text())
    if meta.get("sha256") != sha256_file(MAP):
        raise SystemExit(f"{MAP}: not the map tiny_map.json names; regenerate all (without --only)")
    return {k: v for k, v in meta.items() if k != "command"} | {"built_this_run": False}


def finish(reg: Regression, meta: dict[str, object]) -> None:
    """Check the recording covers what it claims, then write its sidecar."""
    poses = recorded_poses(reg.mcap)
    statuses = [p.status for p in poses]
    if not covers_in_order(statuses, reg.covers):
        raise SystemExit(f"{reg.mcap}: statuses {status_runs(statuses)} do not cover {list(reg.covers)} in "
                         f"order; the filter changed: adjust the plan in {__file__}")
    meta = {"recording": reg.mcap.name, **meta, "scans": len(poses),
            "status_runs": status_runs(statuses), "covers": list(reg.covers)}
    reg.sidecar.write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {reg.mcap} ({reg.mcap.stat().st_size / 1e6:.2f} MB, {len(poses)} scans, "
          f"{status_runs(statuses)}) and {reg.sidecar.name}")


def make_map(work: Path) -> tuple[Path, dict[str, object]]:
    sim_built = not (work / ".complete").exists()  # make_tiny_sim reuses a finished work folder
    tiny = make_tiny_sim(work)
    size = tiny.map_path.stat().st_size
    if size > MAP_MAX_BYTES:
        raise SystemExit(f"{tiny.map_path}: {size / 1e6:.2f} MB, over the {MAP_MAX_BYTES / 1e6} MB committed maps "
                         f"may take; build it from fewer sessions or coarser cells")
    DIR.mkdir(parents=True, exist_ok=True)
    m = NdtMap.load(tiny.map_path)
    # an equal map has other bytes (its header's time and data folder): copying it would only churn git
    kept = MAP.exists() and NdtMap.load(MAP).content_sha256() == m.content_sha256()
    if not kept:
        shutil.copyfile(tiny.map_path, MAP)
    meta = {"file": MAP.name, "sha256": sha256_file(MAP), "world_id": m.world_id, "bytes": MAP.stat().st_size,
            "built_this_run": sim_built,
            "cells": len(m.fine), "resolution_m": m.fine.resolution,
            "made_by": "tests.mcl_fixtures.make_tiny_sim: hyloc sim --preset tiny --seed 0 "
                       f"--config {json.dumps(SIM_CONFIG)} --sessions {' '.join(SIM_TRAIN + SIM_TEST)}; "
                       f"hyloc map build --split train {list(SIM_TRAIN)}"}
    (DIR / "tiny_map.json").write_text(json.dumps({**meta, "command": COMMAND}, indent=2) + "\n")
    print(f"{'kept' if kept else 'wrote'} {MAP} ({MAP.stat().st_size / 1e6:.2f} MB, world {m.world_id})"
          + (": the map built now holds the same" if kept else ""))
    return tiny.root, meta


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=COMMAND, description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, help="work folder for the simulated world (default: a fresh temporary one)")
    p.add_argument("--only", choices=[GP_KIDNAP.name],
                   help="make this recording alone, with the committed map as it is (the others untouched)")
    p.add_argument("--retrain-model", action="store_true",
                   help=f"train {GP_MODEL.name} again even where the committed one fits the plan")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hyloc_regression_") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if args.only is None:
            root, map_meta = make_map(work)
        else:
            root, map_meta = make_tiny_sim(work).root, committed_map_meta()
        common = {"command": COMMAND, "map": map_meta, "node_config": NODE_CONFIG,
                  "filter_config": MclConfig().model_dump(mode="json"), **provenance(bool(map_meta["built_this_run"]))}
        if common["uncommitted"]:
            print(f"warning: uncommitted changes the recordings depend on: {common['uncommitted']}", file=sys.stderr)
        if args.only is None:
            make_pose(root, work, common)
            make_kidnap(root, work, common, str(map_meta["world_id"]))
        make_gp_kidnap(root, work, common, str(map_meta["world_id"]), args.retrain_model)
    return 0


if __name__ == "__main__":
    sys.exit(main())
