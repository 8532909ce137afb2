"""Table II run for real on the tiny simulated world (tests/mcl_fixtures.make_tiny_sim and its map) with a tiny
untrained System 1 (tests/test_gp_serve.created_model: it predicts badly, which is fine for the mechanics):
one attempt in process is deterministic for a seed; its CPU time is the sum of its update times; a kidnap is
detected and re-localised from (near-)true seeds; `hyloc evaluate localisation` end to end gives the same
table2.json on 1 and 2 workers (measured times aside), writes table2.md and PNGs, and refuses another world's
map or model in one line."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common.geometry import make_transform
from common.ndt_map import NdtMap
from common.splits import load_split, world_id
from services.evaluate.__main__ import main as evaluate_main
from services.evaluate.attempt import AttemptRunner, AttemptSpec, Kidnap, outcome
from services.evaluate.localisation import SessionFrames
from services.gp.serve import SeedPredictor
from services.gp.train import load_model
from services.mcl.config import MclConfig
from tests.mcl_fixtures import SIM_TEST, TinySim, make_tiny_sim, sim_available
from tests.test_gp_serve import created_model
from tests.test_gp_synth import BEV

torch.set_num_threads(1)
pytestmark = pytest.mark.skipif(not sim_available(), reason="hyloc sim is not installed")
SESSION = SIM_TEST[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


@pytest.fixture(scope="module")
def model(tiny: TinySim, tmp_path_factory: pytest.TempPathFactory) -> Path:
    images = np.random.default_rng(0).integers(0, 255, (64, BEV.pixels, BEV.pixels), dtype=np.uint8)
    return created_model(tmp_path_factory.mktemp("eval_loc") / "tiny.pt", world_id(tiny.root, load_split(tiny.split)),
                         BEV, images)


@pytest.fixture(scope="module")
def runner(tiny: TinySim, model: Path) -> AttemptRunner:
    net, meta = load_model(model)
    return AttemptRunner(NdtMap.load(tiny.map_path), MclConfig(), SeedPredictor(net, meta, str(model)), BEV)


def test_one_attempt_is_deterministic_for_a_seed(tiny: TinySim, runner: AttemptRunner) -> None:
    frames = SessionFrames(str(tiny.root), SESSION)
    spec = AttemptSpec(0, SESSION, 40, "gp", (5, 0))
    a, b = runner.run(spec, frames, 10), runner.run(spec, frames, 10)
    assert a.status == b.status and np.array_equal(a.error_m, b.error_m) and np.array_equal(a.frame, b.frame)
    assert a.frame.tolist() == list(range(40, 40 + len(a.frame))) and len(a.frame) >= 10
    assert a.status[0] in ("converging", "localised")  # a seed on the first update: an estimate at once
    other = runner.run(AttemptSpec(0, SESSION, 40, "gp", (6, 0)), frames, 10)
    assert not np.array_equal(a.error_m, other.error_m)  # the seed is what drives the filter's randomness


def test_an_observer_sees_every_update_of_the_attempt(tiny: TinySim, runner: AttemptRunner) -> None:
    frames = SessionFrames(str(tiny.root), SESSION)
    spec = AttemptSpec(0, SESSION, 40, "gp", (5, 0))
    views: list[Any] = []
    rows = runner.run(spec, frames, 10, observe=views.append)
    assert [v.n for v in views] == list(range(len(rows.error_m))) and [v.frame for v in views] == rows.frame.tolist()
    assert [v.estimate.status for v in views] == list(rows.status)
    errors = [np.linalg.norm(v.estimate.T_map_base[:3, 3] - v.truth[:3, 3]) for v in views]
    np.testing.assert_allclose(errors, rows.error_m)
    again = runner.run(spec, frames, 10)  # observing changes nothing
    np.testing.assert_array_equal(again.error_m, rows.error_m)


def test_cpu_time_is_the_sum_of_the_update_times(tiny: TinySim, tmp_path: Path, model: Path) -> None:
    """The clock is read around each update (BEV + seed + MCL) and nowhere else; the attempt's time is their sum."""
    reads: list[float] = []

    def clock() -> float:
        reads.append(time.thread_time())
        return reads[-1]

    net, meta = load_model(model)
    r = AttemptRunner(NdtMap.load(tiny.map_path), MclConfig(), SeedPredictor(net, meta, str(model)), BEV,
                      clock=clock)
    rows = r.run(AttemptSpec(1, SESSION, 60, "fixed", (0, 1)), SessionFrames(str(tiny.root), SESSION), 6)
    assert len(reads) == 2 * len(rows.cpu_s)
    np.testing.assert_array_equal(rows.cpu_s, np.diff(reads)[::2])
    assert np.all(rows.cpu_s > 0)
    o = outcome(rows)
    assert o.cpu_s == pytest.approx(float(rows.cpu_s.sum()), rel=1e-12) and o.cpu_s > 0


class NearTruth:
    """A retriever (the `sc` slot) that knows each scan's true pose and answers 1.5 m, 0.1 rad off it."""

    def __init__(self, frames: SessionFrames, idx: range) -> None:
        self.truth = {hashlib.sha1(frames.points(i).tobytes()).hexdigest(): frames.T_map_base[i] for i in idx}

    def query(self, points_base: np.ndarray) -> Any:
        T = self.truth[hashlib.sha1(np.asarray(points_base).tobytes()).hexdigest()]
        off = make_transform(np.array([[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1]]),
                             np.array([1.5, -1.0, 0.0]))

        class Match:
            T_map_base = T @ off

        return Match()


def test_a_kidnap_is_detected_and_relocalised(tiny: TinySim) -> None:
    frames = SessionFrames(str(tiny.root), SESSION)
    start, after, to, n = 20, 30, 250, 70
    idx = range(start, start + after)
    near = NearTruth(frames, range(0, len(frames.stamps_ns)))
    assert len(near.truth) == len(frames.stamps_ns) and idx
    r = AttemptRunner(NdtMap.load(tiny.map_path), MclConfig(), retriever=near)
    rows = r.run(AttemptSpec(2, SESSION, start, "sc", (0, 2), Kidnap(after, to)), frames, n)
    assert rows.frame[after - 1] == start + after - 1 and rows.frame[after] == to  # the scans jumped
    jump = np.linalg.norm(frames.T_map_base[to, :3, 3] - frames.T_map_base[start + after - 1, :3, 3])
    assert jump > 20.0
    o = outcome(rows)
    assert o.success and o.localised_at_kidnap, (o, rows.status)
    assert rows.error_m[after] > 10.0  # the estimate is still where the robot was
    assert o.detected and o.updates_to_detect is not None and o.updates_to_detect <= 10, rows.status[after:]
    assert o.updates_to_relocalise is not None and o.updates_to_relocalised_declared is not None
    assert not o.false_localised  # the detection delay is not counted as a false `localised`


# ---------------------------------------------------------------------------------------------- the command


#: keys of table2.json / attempts.jsonl that say how the run went (workers, folder), not what it found
RUN_KEYS = ("cpu_s", "seconds", "workers", "out", "resume")


def strip_timings(doc: Any) -> Any:
    """table2.json without what is measured (CPU and wall seconds) or says how it was run (RUN_KEYS)."""
    if isinstance(doc, dict):
        return {k: strip_timings(v) for k, v in doc.items()
                if not (k.endswith("time_s") or k.startswith("mean_cpu") or k in RUN_KEYS)}
    if isinstance(doc, list):
        return [strip_timings(v) for v in doc]
    return doc


@pytest.fixture(scope="module")
def two_runs(tiny: TinySim, model: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("eval_loc_cli")
    cfg = base / "cfg.json"
    cfg.write_text(json.dumps({"sc": {"db_min_travel_m": 6.0}}))  # a small Scan Context database: seconds to build
    outs = []
    for w in (1, 2):
        out = base / f"w{w}"
        rc = evaluate_main(["localisation", "--data", str(tiny.root), "--split", str(tiny.split), "--map",
                            str(tiny.map_path), "--model", str(model), "--methods", "gp,fixed,uniform,sc",
                            "--attempts", "3", "--uniform-attempts", "1", "--method-attempts", "sc=2",
                            "--max-updates", "6", "--kidnaps", "1", "--kidnap-after", "3", "--workers", str(w),
                            "--seed", "4", "-o", str(out), "--config", str(cfg), "--no-progress"])
        assert rc == 0
        outs.append(out)
    return outs[0], outs[1]


def test_one_and_two_workers_give_the_same_table(two_runs: tuple[Path, Path]) -> None:
    a, b = (json.loads((p / "table2.json").read_text()) for p in two_runs)
    assert strip_timings(a) == strip_timings(b)
    ra, rb = ((p / "attempts.jsonl").read_text().splitlines() for p in two_runs)
    assert [strip_timings(json.loads(x)) for x in ra] == [strip_timings(json.loads(x)) for x in rb]
    assert a["config"]["evaluate"]["workers"] == 1 and b["config"]["evaluate"]["workers"] == 2


def test_the_command_writes_table2(two_runs: tuple[Path, Path], tiny: TinySim) -> None:
    out = two_runs[1]
    doc = json.loads((out / "table2.json").read_text())
    assert list(doc["methods"]) == ["gp", "fixed", "uniform", "sc"]
    for m, f in doc["methods"].items():
        # DESIGN §8's keys, per_session over the split's test sessions
        for key in ("attempts", "success_rate", "held_success_rate", "mean_time_s", "std_time_s", "median_time_s"):
            assert key in f, (m, key)
        assert sorted(f["per_session"]) == sorted(SIM_TEST)
        assert f["attempts"] == {"uniform": 1, "sc": 2}.get(m, 3)
        assert sum(s["attempts"] for s in f["per_session"].values()) == f["attempts"]
        assert ("kidnap" in f) == (m != "uniform")
    lines = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
    # 3 attempts x gp, fixed + sc's 2 + uniform's 1 + the kidnap for each but uniform (sc: ceil(2 * 1 / 3) = 1)
    assert len(lines) == 3 * 2 + 2 + 1 + 3
    assert all(x["cpu_s"] > 0 and x["updates"] >= 6 for x in lines)
    md = (out / "table2.md").read_text()
    assert "Hybrid, GP covariance (paper)" in md and "| Hybrid, GP covariance |" in md and "Kidnaps" in md
    # the subset methods' own attempts, every method on them: uniform's first 1, sc's first 2
    assert list(doc["paired"]) == ["1", "2"] and list(doc["paired"]["2"]) == ["gp", "fixed", "sc"]
    by_index = {(x["method"], x["index"]): x for x in lines}
    for m in ("gp", "fixed", "sc"):
        assert doc["paired"]["2"][m]["success_rate"] == sum(by_index[m, i]["success"] for i in range(2)) / 2
    assert "The same first 2 attempts for every method that ran them" in md
    for png in ("table2_time_per_session.png", "table2_time_cdf.png"):
        assert (out / png).stat().st_size > 5_000
    assert doc["config"]["world_id"] == world_id(tiny.root, load_split(tiny.split))


def test_a_filter_seed_runs_the_same_attempts_with_other_draws(two_runs: tuple[Path, Path], tiny: TinySim,
                                                              model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--filter-seed: the base seed's attempts (same starts, kidnaps), each filter's generator from (filter
    seed, attempt) (test_one_attempt_is_deterministic_for_a_seed: another seed, other errors); the base seed
    itself as the filter seed gives the default run exactly."""
    import services.evaluate.localisation as loc

    real_run_task, specs = loc.run_task, []

    def recorded(spec: Any, max_updates: int) -> Any:
        specs.append(spec)
        return real_run_task(spec, max_updates)

    monkeypatch.setattr(loc, "run_task", recorded)
    rows = {}
    for fs in ("4", "9"):
        out = two_runs[0].parent / f"filter_seed{fs}"
        assert evaluate_main(["localisation", "--data", str(tiny.root), "--split", str(tiny.split), "--map",
                              str(tiny.map_path), "--model", str(model), "--methods", "gp", "--attempts", "3",
                              "--max-updates", "6", "--kidnaps", "1", "--kidnap-after", "3", "--seed", "4",
                              "--filter-seed", fs, "-o", str(out), "--no-progress"]) == 0
        lines = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
        rows[fs] = [strip_timings(r) for r in lines]
    default = [strip_timings(json.loads(x)) for x in (two_runs[0] / "attempts.jsonl").read_text().splitlines()]
    assert rows["4"] == [r for r in default if r["method"] == "gp"]
    first, again = specs[:4], specs[4:]
    assert [(s.index, s.session, s.start, s.kidnap) for s in again] == [(s.index, s.session, s.start, s.kidnap)
                                                                        for s in first]
    assert [s.seed for s in first] == [(4, i) for i in range(4)] and [s.seed for s in again] == [(9, i)
                                                                                                for i in range(4)]
    assert "filter seed 9" in (out / "table2.md").read_text()
    assert json.loads((out / "table2.json").read_text())["config"]["evaluate"]["filter_seed"] == 9


def test_trace_attempt_reruns_an_attempt_of_a_run(two_runs: tuple[Path, Path],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """bench/trace_attempt.py on a finished run: the same attempts (start, outcome) as the run's, one line per
    update of each."""
    from bench.trace_attempt import main as trace_main

    out = two_runs[0]
    rows = {(r["method"], r["index"]): r for r in map(json.loads, (out / "attempts.jsonl").read_text().splitlines())}
    capsys.readouterr()
    assert trace_main([str(out), "0,3", "--method", "gp"]) == 0
    text = capsys.readouterr().out
    heads = [ln for ln in text.splitlines() if ln.startswith("== attempt")]
    assert len(heads) == 2
    for head, i in zip(heads, (0, 3), strict=True):
        r = rows["gp", i]
        assert head.startswith(f"== attempt {i} {r['session']} start {r['start']} gp: success {r['success']} "
                               f"held {r['held']} updates to success {r['updates_to_success']}, to localised "
                               f"{r['updates_to_localised']}, false localised {r['false_localised']}"), head
    updates = [ln for ln in text.splitlines() if ln.lstrip().split(" ")[0].isdigit()]
    assert len(updates) >= 2 * 6 and all("|" in ln for ln in updates)


def test_an_interrupted_run_resumes_to_the_same_table(two_runs: tuple[Path, Path], tiny: TinySim, model: Path,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Killed after 5 of 12 runs (Ctrl-C in the middle of the 6th), the journal holds the 5; `--resume` runs
    only the other 7 and the table equals the uninterrupted one's; a journal of another run is refused."""
    import services.evaluate.localisation as loc

    out = two_runs[0].parent / "resumed"
    args = ["localisation", "--data", str(tiny.root), "--split", str(tiny.split), "--map", str(tiny.map_path),
            "--model", str(model), "--methods", "gp,fixed,uniform,sc", "--attempts", "3", "--uniform-attempts", "1",
            "--method-attempts", "sc=2", "--max-updates", "6", "--kidnaps", "1", "--kidnap-after", "3", "--workers",
            "1", "--seed", "4", "-o", str(out), "--config", str(two_runs[0].parent / "cfg.json"), "--no-progress"]
    real_run_task, ran = loc.run_task, []

    def interrupted_after_5(spec: Any, max_updates: int) -> Any:
        if len(ran) == 5:
            raise KeyboardInterrupt
        ran.append((spec.index, spec.method))
        return real_run_task(spec, max_updates)

    monkeypatch.setattr(loc, "run_task", interrupted_after_5)
    assert evaluate_main(args) == 130  # Ctrl-C's exit status
    journal = out / "attempts.partial.jsonl"
    lines = journal.read_text().splitlines()
    assert len(lines) == 1 + 5 and not (out / "table2.json").exists()
    with journal.open("a") as f:
        f.write(lines[-1][: len(lines[-1]) // 2])  # a line torn by the kill: dropped, its attempt runs again

    def counted(spec: Any, max_updates: int) -> Any:
        ran.append((spec.index, spec.method))
        return real_run_task(spec, max_updates)

    monkeypatch.setattr(loc, "run_task", counted)
    assert evaluate_main([*args, "--resume"]) == 0
    assert len(ran) == 12 and len(set(ran)) == 12  # 5 before the interruption, the other 7 after it
    a, b = (json.loads((p / "table2.json").read_text()) for p in (two_runs[0], out))
    assert strip_timings(a) == strip_timings(b) and b["config"]["seconds"]["runs_resumed"] == 5
    assert not journal.exists()  # attempts.jsonl holds them all now

    journal.write_text(lines[0] + "\n")
    seed5 = [*args, "--resume"]
    seed5[seed5.index("--seed") + 1] = "5"
    capsys.readouterr()
    assert evaluate_main(seed5) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(journal) in err[0] and "another run" in err[0]


def test_a_time_budget_gives_a_partial_table_and_resume_finishes_it(two_runs: tuple[Path, Path], tiny: TinySim,
                                                                    model: Path, monkeypatch: pytest.MonkeyPatch
                                                                    ) -> None:
    """--budget-minutes: runs stop starting once it is spent; the table covers the finished ones, says so and
    keeps the journal; the same command with --resume (no budget) ends at the uninterrupted run's table."""
    import time as time_module

    import services.evaluate.localisation as loc

    out = two_runs[0].parent / "budget"
    args = ["localisation", "--data", str(tiny.root), "--split", str(tiny.split), "--map", str(tiny.map_path),
            "--model", str(model), "--methods", "gp,fixed,uniform,sc", "--attempts", "3", "--uniform-attempts", "1",
            "--method-attempts", "sc=2", "--max-updates", "6", "--kidnaps", "1", "--kidnap-after", "3", "--workers",
            "1", "--seed", "4", "-o", str(out), "--config", str(two_runs[0].parent / "cfg.json"), "--no-progress"]
    real_run_task = loc.run_task

    def slow(spec: Any, max_updates: int) -> Any:
        time_module.sleep(2.0)  # 12 runs of >= 2 s against a budget of 6 s: some finish, most do not
        return real_run_task(spec, max_updates)

    monkeypatch.setattr(loc, "run_task", slow)
    assert evaluate_main([*args, "--budget-minutes", "0.1"]) == 0
    doc = json.loads((out / "table2.json").read_text())
    p = doc["partial"]
    assert 0 < p["runs_done"] < p["runs_planned"] == 12
    assert sum(done for done, _ in p["per_method"].values()) == p["runs_done"]
    runs = sum(f["attempts"] + f.get("kidnap", {}).get("attempts", 0) for f in doc["methods"].values())
    assert runs == p["runs_done"]
    assert "Partial run" in (out / "table2.md").read_text()
    assert (out / "attempts.partial.jsonl").exists()
    monkeypatch.setattr(loc, "run_task", real_run_task)
    assert evaluate_main([*args, "--resume"]) == 0
    a, b = (json.loads((q / "table2.json").read_text()) for q in (two_runs[0], out))
    assert "partial" not in b and strip_timings(a) == strip_timings(b)
    assert b["config"]["seconds"]["runs_resumed"] == p["runs_done"]


def test_another_worlds_map_or_model_is_refused(tiny: TinySim, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    other = created_model(tmp_path / "other.pt", "elsewhere:0123456789abcdef", BEV,
                          np.zeros((8, BEV.pixels, BEV.pixels), np.uint8))
    args = ["localisation", "--data", str(tiny.root), "--split", str(tiny.split), "--map", str(tiny.map_path),
            "-o", str(tmp_path / "o"), "--attempts", "1", "--max-updates", "2", "--no-progress"]
    assert evaluate_main([*args, "--model", str(other)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "elsewhere:0123456789abcdef" in err[0] and "another dataset or split" in err[0]
    split = json.loads(tiny.split.read_text())
    moved = tmp_path / "split.json"
    moved.write_text(json.dumps({**split, "train": split["train"][:-1]}))  # another training set: another world
    assert evaluate_main([*args[:3], "--split", str(moved), *args[5:], "--model", str(other)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tiny.map_path) in err[0] and "map of world" in err[0]
    assert not (tmp_path / "o").exists()


def test_dump_config_names_every_flag(capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate_main(["localisation", "--methods", "gp,sc", "--attempts", "7", "--kidnaps", "2",
                          "--dump-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["methods"] == ["gp", "sc"] and cfg["attempts"] == 7 and cfg["kidnaps"] == 2
    for key in ("data", "split", "map", "model", "out", "workers", "seed", "max_updates", "uniform_attempts",
                "kidnap_after", "filter", "sc"):
        assert key in cfg
    assert cfg["filter"]["n_sys2"] == 500
