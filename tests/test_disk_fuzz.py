"""Bad input on disk (issue 11): seeded fuzzing of every file hyloc reads.

Each reader is fed truncated, bit-flipped and hand-damaged copies of small real files (a `hyloc sim` session,
a slice of a committed regression recording, the committed NDT map and GP model) and must either return the
data — identical to the original wherever the format can prove it (CRCs, SHA-256) — or raise its HylocError
subclass naming the file; never another exception, never unpickled code. CLIs turn those errors into one line
and exit code 1. The mutations come from one seeded numpy Generator per test, so a failure reproduces.
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common import nclt
from common.errors import DatasetError, MapError, ModelError, RecordingError
from common.gp_checkpoint import digest, load_checkpoint, save_checkpoint
from common.ndt_map import NdtLevel, NdtMap
from common.recording import RecordedMessage, RecordingWriter, read_recording, recording_summary, recover_recording
from services.cli import available
from services.cli import main as hyloc_main
from services.replayer.mcap_source import McapSource, verify_chunks
from tests.support.procs import REPO, free_port
from tests.test_cli import NEEDS  # what a command needs before --dump-config prints

REGRESSION = REPO / "recordings" / "regression"
DATE = "2012-01-08"
N_SCANS = 8


def mutate(data: bytes, rng: np.random.Generator, kind: str) -> bytes:
    """`data` cut at a random length ("truncate"), with 1-3 random bits flipped ("flip"), or with one random
    byte replaced ("byte")."""
    b = bytearray(data)
    if kind == "truncate":
        return bytes(b[: int(rng.integers(0, len(b)))])
    if kind == "flip":
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        return bytes(b)
    assert kind == "byte"
    b[int(rng.integers(len(b)))] = int(rng.integers(256))
    return bytes(b)


KINDS = ("truncate", "flip", "byte")


def names(e: pytest.ExceptionInfo[BaseException], path: Path) -> bool:
    return str(path) in str(e.value)


# ======================================================================= NCLT


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One `hyloc sim --preset tiny` session of 8 scans (velodyne_sync, ground truth, both odometries, covs)."""
    base = tmp_path_factory.mktemp("disk_fuzz_sim")
    cfg = base / "sim.json"
    cfg.write_text(json.dumps({"route": {"scans_per_session": [N_SCANS, N_SCANS]}}))
    subprocess.run([sys.executable, "-m", "services.sim", "--preset", "tiny", "--out", str(base / "nclt"),
                    "--config", str(cfg), "--no-progress", "--sessions", DATE],
                   check=True, capture_output=True, timeout=300, cwd=REPO)
    return base / "nclt"


def first_scan(root: Path) -> Path:
    return sorted((root / DATE / "velodyne_sync").glob("*.bin"))[0]


def test_velodyne_sync_damaged_scans_decode_or_name_the_file(sim_root: Path, tmp_path: Path) -> None:
    """Any 8-byte-aligned bytes are valid records, so a damaged scan must decode to exactly the records it
    still holds (the untouched ones bit-identical to the original); anything else is a DatasetError naming it."""
    good = first_scan(sim_root).read_bytes()
    ref_pts, ref_i, ref_l = nclt.decode_velodyne_records(good)
    rng = np.random.default_rng(11)
    p = tmp_path / "1326052800000000.bin"
    outcomes = {"data": 0, "error": 0}
    for t in range(150):
        kind = KINDS[t % 3]
        data = mutate(good, rng, kind)
        p.write_bytes(data)
        if len(data) == 0 or len(data) % 8:
            with pytest.raises(DatasetError) as e:
                nclt.read_velodyne_sync(p)
            assert names(e, p)
            outcomes["error"] += 1
            continue
        pts, inten, laser = nclt.read_velodyne_sync(p)
        n = len(data) // 8
        assert pts.shape == (n, 3) and pts.dtype == np.float32 and inten.shape == laser.shape == (n,)
        assert np.all(np.isfinite(pts)) and np.all(np.abs(pts) <= 227.675 + 1e-3)
        same = np.all(np.frombuffer(data, np.uint8).reshape(n, 8) == np.frombuffer(good, np.uint8)[:n * 8]
                      .reshape(n, 8), axis=1)  # records whose 8 bytes the mutation left alone
        assert np.array_equal(pts[same], ref_pts[:n][same]) and np.array_equal(inten[same], ref_i[:n][same])
        assert np.array_equal(laser[same], ref_l[:n][same])
        outcomes["data"] += 1
    assert outcomes["data"] > 0 and outcomes["error"] > 0  # both branches were exercised


def test_velodyne_hits_damaged_stream_yields_a_prefix_or_names_the_file(sim_root: Path, tmp_path: Path) -> None:
    """velodyne_hits.bin built from the simulated scans (5 packets): a damaged stream yields whole packets and
    then either ends or raises DatasetError naming the file; what it yielded before a truncation is exactly the
    original packets' prefix."""
    rng = np.random.default_rng(12)
    packets = []
    for k, f in enumerate(sorted((sim_root / DATE / "velodyne_sync").glob("*.bin"))[:5]):
        p_ned, inten, laser = nclt.decode_velodyne_records_ned(f.read_bytes())
        take = rng.choice(len(p_ned), 60, replace=False)  # small packets keep the file (and the test) small
        packets.append((1_326_052_800_000_000 + 100_000 * k, p_ned[take], inten[take], laser[take]))
    src = tmp_path / "good_hits.bin"
    nclt.write_velodyne_hits(src, packets)
    good = src.read_bytes()
    ref = list(nclt.iter_velodyne_hits(src))
    assert len(ref) == 5
    p = tmp_path / "velodyne_hits.bin"
    errors = 0
    for t in range(300):
        kind = KINDS[t % 3]
        p.write_bytes(mutate(good, rng, kind))
        got: list[Any] = []
        try:
            for packet in nclt.iter_velodyne_hits(p):
                got.append(packet)
        except DatasetError as e:
            assert str(p) in str(e)
            errors += 1
        for utime, pts, inten, laser in got:
            assert pts.ndim == 2 and pts.shape[1] == 3 and np.all(np.isfinite(pts)) and isinstance(utime, int)
            assert inten.shape == laser.shape == (len(pts),)
        if kind == "truncate":
            assert len(got) < len(ref)
            for (u, pts, inten, laser), (ru, rpts, ri, rl) in zip(got, ref, strict=False):
                assert u == ru and np.array_equal(pts, rpts) and np.array_equal(inten, ri)
                assert np.array_equal(laser, rl)
    assert errors > 100


CSVS = {
    "ground truth": f"ground_truth/groundtruth_{DATE}.csv",
    "odometry 100 Hz": f"{DATE}/odometry_mu_100hz.csv",
    "odometry covariance 100 Hz": f"{DATE}/odometry_cov_100hz.csv",
    "relative odometry": f"{DATE}/odometry_mu.csv",
    "ground-truth covariance": f"ground_truth_cov/cov_{DATE}.csv",
}


def open_everything(root: Path) -> nclt.NcltSession:
    """Every reader of a session: open (ground truth, odometry + cov, scan list), the optional files, scans."""
    s = nclt.NcltSession.open(root, DATE)
    s.odometry_relative()
    s.ground_truth_cov()
    s.odometry_cov_at_scans()
    for scan in s:
        assert scan.points_base.shape[0] > 0
    return s


@pytest.mark.parametrize("what", sorted(CSVS))
def test_damaged_csvs_open_or_name_the_file(sim_root: Path, tmp_path: Path, what: str) -> None:
    """A damaged CSV either still reads (a digit flipped into another digit, a cut at a line end) with every
    kept scan inside the ground truth, or gives a DatasetError naming that CSV (never a parse traceback)."""
    root = tmp_path / "nclt"
    shutil.copytree(sim_root, root)
    target = root / CSVS[what]
    good = target.read_bytes()
    rng = np.random.default_rng(13 + sorted(CSVS).index(what))
    outcomes = {"data": 0, "error": 0}
    for t in range(24):
        target.write_bytes(mutate(good, rng, KINDS[t % 3]))
        try:
            s = open_everything(root)
        except DatasetError as e:
            assert str(target) in str(e), f"{what}: {e}"
            outcomes["error"] += 1
            continue
        assert 0 < len(s) <= N_SCANS and np.all(s.ground_truth.covers(s.stamps_ns))
        outcomes["data"] += 1
    assert outcomes["error"] > 0


def _csv_lines(p: Path) -> list[str]:
    return p.read_text().splitlines(keepends=True)


def test_session_skips_and_counts_nan_rows_and_scans_past_a_cut_ground_truth(sim_root: Path, tmp_path: Path
                                                                              ) -> None:
    """Where the design drops and counts (nclt_session's `skipped`): NaN rows, and scans no longer inside the
    ground truth once its file is cut at a line end; the counts equal what was damaged, computed here."""
    root = tmp_path / "nclt"
    shutil.copytree(sim_root, root)
    rng = np.random.default_rng(14)
    gt, odom = root / CSVS["ground truth"], root / CSVS["odometry 100 Hz"]
    clean = nclt.NcltSession.open(root, DATE)
    assert not any(clean.skipped.values())
    for path, key in ((gt, "ground_truth_nan_rows"), (odom, "odometry_nan_rows")):
        lines = _csv_lines(path)
        rows = rng.choice(np.arange(5, len(lines) - 5), 7, replace=False)  # inside: the span stays the same
        for r in rows:
            cells = lines[r].rstrip("\n").split(",")
            cells[1 + int(rng.integers(6))] = "nan"
            lines[r] = ",".join(cells) + "\n"
        path.write_text("".join(lines))
        s = nclt.NcltSession.open(root, DATE, max_gap_s=None)
        assert s.skipped[key] == 7 and len(s) == len(clean)
    # cut the ground truth at a line end halfway through the scans: the later scans are dropped and counted
    lines = _csv_lines(gt)
    u_gt = np.array([int(x.split(",")[0]) for x in lines])
    cut_u = (clean.utimes[3] + clean.utimes[4]) // 2
    keep = int(np.searchsorted(u_gt, cut_u))
    gt.write_text("".join(lines[:keep]))
    s = nclt.NcltSession.open(root, DATE, max_gap_s=None)
    beyond = int(np.count_nonzero(clean.utimes > u_gt[keep - 1]))
    assert beyond == N_SCANS - 4
    assert s.skipped["scans_outside_ground_truth"] == beyond and len(s) == N_SCANS - beyond
    # a corrupt scan fails for that scan only (the replayer skips and counts it), the others decode
    first_scan(root).write_bytes(first_scan(sim_root).read_bytes()[:-3])
    with pytest.raises(DatasetError) as e:
        s.scan(0)
    assert names(e, first_scan(root))
    assert all(s.scan(i).points_base.shape[0] > 0 for i in range(1, len(s)))


# ======================================================================= MCAP


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[RecordedMessage]]:
    """The first 60 messages of tiny_pose.mcap (odom, ground truth, scans, poses), rewritten with a chunk
    closed every 10 messages: 6 chunks, so damage can fall in a chunk, between chunks or in the summary."""
    msgs = []
    for m in read_recording(REGRESSION / "tiny_pose.mcap"):
        msgs.append(m)
        if len(msgs) == 60:
            break
    path = tmp_path_factory.mktemp("disk_fuzz_mcap") / "good.mcap"
    with RecordingWriter(path, chunk_size=1 << 24) as w:
        for i, m in enumerate(msgs, 1):
            w.write(m.key, m.payload, m.encoding, m.log_time_ns)
            if i % 10 == 0:
                w.flush()
    assert list(read_recording(path)) == msgs and recording_summary(path)["chunk_count"] == 6
    return path, msgs


def _chunk_ends(path: Path) -> list[int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes)


def test_damaged_recordings_read_identically_or_name_the_file(recording: tuple[Path, list[RecordedMessage]],
                                                              tmp_path: Path) -> None:
    """read_recording (CRCs on) gives every original message unchanged or a RecordingError naming the file;
    the summary and the replayer's source likewise; recovery salvages exactly a prefix of the messages, and
    after a cut every message of each chunk that ended before the cut."""
    good_path, msgs = recording
    good = good_path.read_bytes()
    ends = _chunk_ends(good_path)
    rng = np.random.default_rng(21)
    p, out = tmp_path / "damaged.mcap", tmp_path / "recovered.mcap"
    counts = {"read": 0, "refused": 0, "salvaged": 0}
    for t in range(120):
        kind = ("truncate", "flip")[t % 2]
        data = mutate(good, rng, kind)
        p.write_bytes(data)
        try:
            got = list(read_recording(p))
            assert got == msgs  # a CRC would have caught any change to a message
            counts["read"] += 1
        except RecordingError as e:
            assert str(p) in str(e)
            counts["refused"] += 1
        for fn in (recording_summary, lambda q: list(McapSource(q)())):
            try:
                fn(p)
            except RecordingError as e:
                assert str(p) in str(e)
        try:
            rep = recover_recording(p, out)
        except RecordingError as e:  # nothing to salvage (no valid first record): no output is left behind
            assert str(p) in str(e) and not out.exists()
            continue
        salvaged = list(read_recording(out))
        assert rep.messages == len(salvaged) and salvaged == msgs[:len(salvaged)]
        if kind == "truncate":
            assert len(salvaged) >= 10 * sum(e <= len(data) for e in ends)
        counts["salvaged"] += len(salvaged)
    assert counts["read"] > 0 and counts["refused"] > 50 and counts["salvaged"] > 0


@pytest.mark.parametrize("case", ["zero-length", "wrong magic", "just the magic", "text"])
def test_not_a_recording_is_refused_everywhere(tmp_path: Path, case: str,
                                               recording: tuple[Path, list[RecordedMessage]]) -> None:
    good = recording[0].read_bytes()
    data = {"zero-length": b"", "wrong magic": b"\x89NOTMCAP" + good[8:], "just the magic": good[:8],
            "text": b"hello, I am not a recording\n" * 10}[case]
    p = tmp_path / "bad.mcap"
    p.write_bytes(data)
    for fn in (lambda: list(read_recording(p)), lambda: recording_summary(p), lambda: McapSource(p),
               lambda: recover_recording(p, tmp_path / "out.mcap")):
        with pytest.raises(RecordingError) as e:
            fn()
        assert names(e, p)
    assert not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("case", ["zero-length", "wrong magic", "truncated", "flipped chunk"])
def test_replay_mcap_cli_exits_1_with_one_line(tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str],
                                               recording: tuple[Path, list[RecordedMessage]]) -> None:
    """`hyloc replay mcap BAD.mcap`: exit 1, one `hyloc: error:` line naming the file, no traceback. The first
    three fail before the bus opens; a bad chunk behind a valid summary is found while replaying (on a private
    port nobody listens on), after the chunks before it went out."""
    good_path, _ = recording
    good = good_path.read_bytes()
    ends = _chunk_ends(good_path)
    flipped = bytearray(good)
    flipped[(ends[1] + ends[2]) // 2] ^= 0x10  # inside the third chunk's compressed records
    data = {"zero-length": b"", "wrong magic": b"NOTMCAP!" + good[8:], "truncated": good[: len(good) // 2],
            "flipped chunk": bytes(flipped)}[case]
    p = tmp_path / "BAD.mcap"
    p.write_bytes(data)
    port = free_port()
    rc = hyloc_main(["replay", "mcap", str(p), "--rate", "max", "--wait-subscribers", "0", "--no-progress",
                     "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"])
    out, err = capsys.readouterr()
    assert rc == 1
    assert err.startswith("hyloc: error: ") and err.count("\n") == 1 and str(p) in err, err
    assert "Traceback" not in out + err
    if case == "flipped chunk":
        assert "out 20," in out  # the two chunks before the damaged one were replayed


def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    """(start offset, length) of every chunk record, in file order."""
    return sorted((ci.chunk_start_offset, ci.chunk_length) for ci in _summary(path).chunk_indexes)


def _summary(path: Path) -> Any:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def test_verify_chunks_names_each_damaged_chunk(recording: tuple[Path, list[RecordedMessage]],
                                                 tmp_path: Path) -> None:
    """verify_chunks (`replay mcap --verify`) passes the intact recording and, for a bit flipped in the records of
    any one of its 6 chunks, raises a RecordingError naming the file and that chunk's byte offset."""
    good_path, _ = recording
    good = good_path.read_bytes()
    assert verify_chunks(good_path) == 6
    rng = np.random.default_rng(23)
    p = tmp_path / "damaged.mcap"
    for n, (start, length) in enumerate(_chunk_spans(good_path), 1):
        b = bytearray(good)  # in the compressed records (the CRC covers them; the chunk's header times it does not)
        b[start + int(rng.integers(length // 4, length))] ^= 1 << int(rng.integers(8))
        p.write_bytes(bytes(b))
        with pytest.raises(RecordingError) as e:
            verify_chunks(p)
        assert names(e, p) and f"chunk {n} of 6 at byte offset {start}:" in str(e.value), e.value


@pytest.mark.parametrize("case", ["flipped chunk", "intact"])
def test_replay_mcap_verify_fails_before_the_bus_opens(tmp_path: Path, case: str, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str],
                                                       recording: tuple[Path, list[RecordedMessage]]) -> None:
    """`hyloc replay mcap --verify` with the damaged third chunk of test_replay_mcap_cli_exits_1_with_one_line:
    exit 1 with one line naming the file and the chunk's offset, and the replay (the bus) never starts, where
    without --verify the 20 messages before it went out. The intact recording replays in full."""
    import services.replayer.node as replay_node

    good_path, msgs = recording
    data = bytearray(good_path.read_bytes())
    ends = _chunk_ends(good_path)
    start3 = _chunk_spans(good_path)[2][0]
    if case == "flipped chunk":
        data[(ends[1] + ends[2]) // 2] ^= 0x10
    p = tmp_path / "replayed.mcap"
    p.write_bytes(bytes(data))
    started: list[int] = []
    real_run = replay_node.run_replay

    def run_replay(*a: Any, **k: Any) -> int:
        started.append(1)
        return real_run(*a, **k)

    monkeypatch.setattr(replay_node, "run_replay", run_replay)
    port = free_port()
    rc = hyloc_main(["replay", "mcap", str(p), "--verify", "--rate", "max", "--wait-subscribers", "0",
                     "--no-progress", "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"])
    out, err = capsys.readouterr()
    if case == "intact":
        assert rc == 0 and started and f"out {len(msgs)}," in out, out + err
        return
    assert rc == 1 and not started, out + err
    assert err.startswith("hyloc: error: ") and err.count("\n") == 1 and str(p) in err, err
    assert f"chunk 3 of 6 at byte offset {start3}:" in err and "Traceback" not in out + err


# ======================================================================= NDT map


@pytest.fixture(scope="module")
def small_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, NdtMap]:
    """The committed tiny map cut to 300 cells and 40 explored positions (fast to fuzz), saved with checksums."""
    m = NdtMap.load(REGRESSION / "tiny_map.npz")
    levels = tuple(NdtLevel(lv.resolution, lv.ijk[:300].copy(), lv.means[:300].copy(), lv.covs[:300].copy(),
                            lv.counts[:300].copy()) for lv in m.levels)
    small = NdtMap(levels, m.explored_positions[:40].copy(), m.world_id, m.build_config, m.created_utc)
    path = small.save(tmp_path_factory.mktemp("disk_fuzz_map") / "small_map.npz")
    return path, small


def assert_same_map(a: NdtMap, b: NdtMap) -> None:
    assert a.world_id == b.world_id and len(a.levels) == len(b.levels)
    for la, lb in zip(a.levels, b.levels, strict=True):
        for f in ("ijk", "means", "covs", "counts"):
            assert np.array_equal(getattr(la, f), getattr(lb, f))
    assert np.array_equal(a.explored_positions, b.explored_positions)


def test_damaged_map_loads_identically_or_is_refused(small_map: tuple[Path, NdtMap], tmp_path: Path) -> None:
    """Truncated or bit-flipped map files: MapError naming the file, or (a flip in zip bookkeeping the
    checksums do not cover) the very same map. Found by this test and fixed in NdtMap.load: a flipped
    compression-method field raised NotImplementedError and a flipped .npy header tokenize.TokenError."""
    good_path, good_map = small_map
    good = good_path.read_bytes()
    rng = np.random.default_rng(31)
    p = tmp_path / "damaged_map.npz"
    refused = 0
    for t in range(300):
        p.write_bytes(mutate(good, rng, KINDS[t % 3]))
        try:
            loaded = NdtMap.load(p)
        except MapError as e:
            assert str(p) in str(e)
            refused += 1
            continue
        assert_same_map(loaded, good_map)
    assert refused > 250


def _npz_arrays(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(bytes(arrays.pop("header")).decode()), arrays


def _write_npz(path: Path, header: Any, arrays: dict[str, np.ndarray], *, rehash: bool = True) -> None:
    """An npz as NdtMap.save writes it, with the header's checksums recomputed over the (tampered) arrays."""
    from common.ndt_map import _digest

    if rehash and isinstance(header, dict):
        header["sha256"] = {k: _digest(v) for k, v in arrays.items()}
    np.savez(path, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)  # type: ignore[arg-type]


def _tamper_level(field: str, value: Any) -> Callable[[dict[str, Any], dict[str, np.ndarray]], object]:
    def f(h: dict[str, Any], a: dict[str, np.ndarray]) -> None:
        h["levels"][0][field] = value
    return f


MAP_TAMPERS: dict[str, Callable[[dict[str, Any], dict[str, np.ndarray]], object]] = {
    "n_cells disagrees with the arrays": _tamper_level("n_cells", 299),
    "n_cells not a number": _tamper_level("n_cells", "many"),
    "n_cells null": _tamper_level("n_cells", None),
    "resolution not a number": _tamper_level("resolution", [1]),
    "resolution negative": _tamper_level("resolution", -1.0),
    "level not an object": lambda h, a: h.__setitem__("levels", [7]),
    "no levels": lambda h, a: h.__setitem__("levels", []),
    "a level without arrays": lambda h, a: h["levels"].append({"resolution": 2.0, "n_cells": 3}),
    "means float32": lambda h, a: a.__setitem__("L0_means", a["L0_means"].astype(np.float32)),
    "counts float": lambda h, a: a.__setitem__("L0_counts", a["L0_counts"].astype(np.float64)),
    "covs (M, 3)": lambda h, a: a.__setitem__("L0_covs", a["L0_covs"][:, :3].copy()),
    "ijk missing": lambda h, a: a.pop("L0_ijk"),
    "explored missing": lambda h, a: a.pop("explored_positions"),
    "explored (K, 2)": lambda h, a: a.__setitem__("explored_positions", a["explored_positions"][:, :2].copy()),
    "explored as text": lambda h, a: a.__setitem__("explored_positions",
                                                    a["explored_positions"].astype(str)),
    "other format": lambda h, a: h.__setitem__("format", "not-a-map"),
    "other version": lambda h, a: h.__setitem__("version", 99),
    "build_config not an object": lambda h, a: h.__setitem__("build_config", 3),
    "no world_id": lambda h, a: h.pop("world_id"),
}


@pytest.mark.parametrize("case", sorted(MAP_TAMPERS))
def test_tampered_map_with_recomputed_checksums_is_refused(small_map: tuple[Path, NdtMap], tmp_path: Path,
                                                           case: str) -> None:
    """Valid checksums prove nothing about structure: every tamper that keeps them valid is still a MapError
    naming the file (not a KeyError/TypeError/ValueError from inside the loader, nor a map that breaks later)."""
    header, arrays = _npz_arrays(small_map[0])
    MAP_TAMPERS[case](header, arrays)
    p = tmp_path / "tampered_map.npz"
    _write_npz(p, header, arrays)
    with pytest.raises(MapError) as e:
        NdtMap.load(p)
    assert names(e, p), e.value


def test_map_header_that_is_not_a_json_object_is_refused(small_map: tuple[Path, NdtMap], tmp_path: Path) -> None:
    _, arrays = _npz_arrays(small_map[0])
    p = tmp_path / "tampered_map.npz"
    for header in ([1, 2], "text", None, json.loads("[" * 50 + "]" * 50)):
        _write_npz(p, header, arrays, rehash=False)
        with pytest.raises(MapError) as e:
            NdtMap.load(p)
        assert names(e, p)
    np.savez(p, header=np.frombuffer(b"[" * 100_000, np.uint8), **arrays)  # type: ignore[arg-type]
    with pytest.raises(MapError, match="not JSON"):  # nested too deep for the parser: RecursionError, refused
        NdtMap.load(p)


class MarkerPayload:
    """Unpickling this runs `Path(marker).touch()`: the proof that a loader executed pickled code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


def test_pickle_bombs_are_refused_without_running(small_map: tuple[Path, NdtMap], tmp_path: Path) -> None:
    """Map files whose payload would create a marker file when unpickled: a raw pickle, an npz with an
    object array in place of the header or of a checksummed array. MapError, and no marker."""
    marker = tmp_path / "code_ran"
    bomb = pickle.dumps(MarkerPayload(marker))
    pickle.loads(bomb)  # the payload is live: unpickling it does create the marker
    assert marker.exists()
    marker.unlink()
    header, arrays = _npz_arrays(small_map[0])
    obj = np.empty(1, dtype=object)
    obj[0] = MarkerPayload(marker)
    (tmp_path / "raw pickle.npz").write_bytes(bomb)
    np.savez(tmp_path / "object header.npz", header=obj, **arrays)  # type: ignore[arg-type]
    _write_npz(tmp_path / "object array.npz", header, {**arrays, "L0_means": obj}, rehash=False)
    for name in ("raw pickle", "object header", "object array"):
        p = tmp_path / f"{name}.npz"
        with pytest.raises(MapError) as e:
            NdtMap.load(p)
        assert names(e, p)
        assert not marker.exists(), f"{name}: pickled code ran"


# ======================================================================= GP model


@pytest.fixture(scope="module")
def gp_bytes() -> bytes:
    return (REGRESSION / "tiny_gp.pt").read_bytes()


def _load_model(p: Path) -> tuple[Any, dict[str, Any]]:
    from services.gp.train import load_model

    return load_model(p)


def test_damaged_model_loads_identically_or_is_refused(gp_bytes: bytes, tmp_path: Path) -> None:
    """Truncated or bit-flipped checkpoints: ModelError naming the file, or (a flip in zip bookkeeping outside
    the SHA-256) the same weights."""
    ref_net, ref_meta = _load_model(REGRESSION / "tiny_gp.pt")
    ref = ref_net.state_dict()
    rng = np.random.default_rng(41)
    p = tmp_path / "damaged_gp.pt"
    refused = 0
    for t in range(60):
        p.write_bytes(mutate(gp_bytes, rng, KINDS[t % 3]))
        try:
            net, meta = _load_model(p)
        except ModelError as e:
            assert str(p) in str(e)
            refused += 1
            continue
        assert meta == ref_meta and all(torch.equal(v, ref[k]) for k, v in net.state_dict().items())
    assert refused > 40


def _rehashed(raw: dict[str, Any]) -> dict[str, Any]:
    raw["sha256"] = digest(raw["tensors"], raw["meta_json"])
    return raw


def _doc(fn: Callable[[dict[str, Any]], Any]) -> Callable[[dict[str, Any]], None]:
    """A tamper of the decoded meta_json document (fn may return a replacement document)."""
    def f(raw: dict[str, Any]) -> None:
        doc = json.loads(raw["meta_json"])
        new = fn(doc)
        raw["meta_json"] = json.dumps(doc if new is None else new, sort_keys=True)
    return f


def _first(raw: dict[str, Any]) -> str:
    return sorted(raw["tensors"])[0]


MODEL_TAMPERS: dict[str, Callable[[dict[str, Any]], None]] = {
    "meta_json not JSON": lambda r: r.__setitem__("meta_json", "{not json"),
    "meta_json nested too deep": lambda r: r.__setitem__("meta_json", "[" * 100_000 + "]" * 100_000),
    "meta_json a list": _doc(lambda d: [d]),
    "meta missing": _doc(lambda d: d.pop("meta")),
    "meta a list": _doc(lambda d: d.__setitem__("meta", [1])),
    "state missing": _doc(lambda d: d.pop("state")),
    "state a number": _doc(lambda d: d.__setitem__("state", 3)),
    "a tensor the skeleton names is missing": lambda r: r["tensors"].pop(_first(r)),
    "a weight of the wrong shape": lambda r: r["tensors"].__setitem__(_first(r), torch.zeros(7)),
    "kind of another model": _doc(lambda d: d["meta"].__setitem__("kind", "other")),
    "config with an unknown key": _doc(lambda d: d["meta"]["config"].__setitem__("zzz", 1)),
}


@pytest.mark.parametrize("case", sorted(MODEL_TAMPERS))
def test_tampered_model_with_recomputed_checksum_is_refused(tmp_path: Path, case: str) -> None:
    """A checkpoint edited and re-hashed (the SHA-256 matches) but with the wrong structure: ModelError naming
    the file. Found by this test and fixed in load_checkpoint: meta_json that is not a JSON object with meta and
    state raised JSONDecodeError/KeyError/AttributeError, a skeleton naming a missing tensor KeyError."""
    raw = torch.load(REGRESSION / "tiny_gp.pt", map_location="cpu", weights_only=True)
    MODEL_TAMPERS[case](raw)
    p = tmp_path / "tampered_gp.pt"
    torch.save(_rehashed(raw), p)
    with pytest.raises(ModelError) as e:
        _load_model(p)
    assert names(e, p) and "\n" not in str(e.value), e.value


def _weight(state: dict[str, Any]) -> str:
    return sorted(state["model"])[0]


#: tampers of the checkpoint's content (meta, state), written back by save_checkpoint: the SHA-256 matches and
#: load_checkpoint's structure checks pass, so only load_model can refuse them
CONTENT_TAMPERS: dict[str, Callable[[dict[str, Any], dict[str, Any]], object]] = {
    "stage missing": lambda m, s: m.pop("stage"),
    "stage text": lambda m, s: m.__setitem__("stage", "two"),
    "stage a list": lambda m, s: m.__setitem__("stage", [2]),
    "stage 3": lambda m, s: m.__setitem__("stage", 3),
    "stage true": lambda m, s: m.__setitem__("stage", True),
    "config missing": lambda m, s: m.pop("config"),
    "config a list": lambda m, s: m.__setitem__("config", [1]),
    "config two wrong types": lambda m, s: m["config"].update(crop_px="x", seed="y"),
    "model missing": lambda m, s: s.pop("model"),
    "model a list": lambda m, s: s.__setitem__("model", [1]),
    "a weight that is a number": lambda m, s: s["model"].__setitem__(_weight(s), 5),
    "a weight keyed by an int": lambda m, s: s["model"].__setitem__(3, torch.zeros(1)),
    "an unexpected weight": lambda m, s: s["model"].__setitem__("zzz", torch.zeros(1)),
    "a weight missing": lambda m, s: s["model"].pop(_weight(s)),
    "NaN weights": lambda m, s: s["model"][_weight(s)].fill_(float("nan")),
}


@pytest.mark.parametrize("case", sorted(CONTENT_TAMPERS))
def test_model_with_wrong_content_is_refused_in_one_line(tmp_path: Path, case: str) -> None:
    """A well-formed, correctly hashed checkpoint whose meta or weights are wrong: a one-line ModelError naming
    the file. Found by the disk fuzz, fixed in load_model: a missing or non-integer stage raised KeyError/
    ValueError, a stage 3 or True loaded as stage 1, a non-dict state_dict TypeError, an int key AttributeError,
    NaN weights loaded, and config/state_dict mismatches embedded pydantic's and torch's multi-line text."""
    meta, state = load_checkpoint(REGRESSION / "tiny_gp.pt")
    CONTENT_TAMPERS[case](meta, state)
    p = tmp_path / "tampered_gp.pt"
    save_checkpoint(p, meta, state)
    with pytest.raises(ModelError) as e:
        _load_model(p)
    assert names(e, p) and "\n" not in str(e.value), e.value


def test_model_entry_that_is_not_a_tensor_is_refused(tmp_path: Path) -> None:
    raw = torch.load(REGRESSION / "tiny_gp.pt", map_location="cpu", weights_only=True)
    raw["tensors"][_first(raw)] = [1.0, 2.0]  # weights_only admits lists: digest() would crash on it
    p = tmp_path / "tampered_gp.pt"
    torch.save(raw, p)
    with pytest.raises(ModelError, match="expected tensors named by strings") as e:
        _load_model(p)
    assert names(e, p)


def test_model_pickle_bombs_are_refused_without_running(gp_bytes: bytes, tmp_path: Path) -> None:
    """Checkpoints whose payload would create a marker file when unpickled: refused by weights_only=True with a
    ModelError, and no marker. The same file loaded without weights_only does create it (the payload is live)."""
    marker = tmp_path / "code_ran"
    raw = torch.load(REGRESSION / "tiny_gp.pt", map_location="cpu", weights_only=True)
    cases = {
        "beside the tensors": {**raw, "extra": MarkerPayload(marker)},
        "as a tensor": {**raw, "tensors": {**raw["tensors"], _first(raw): MarkerPayload(marker)}},
        "instead of the dict": MarkerPayload(marker),
    }
    for name, obj in cases.items():
        p = tmp_path / f"bomb {name}.pt"
        torch.save(obj, p)
        with pytest.raises(ModelError) as e:
            _load_model(p)
        assert names(e, p) and not marker.exists(), name
    torch.load(tmp_path / "bomb instead of the dict.pt", weights_only=False)
    assert marker.exists()
    marker.unlink()
    p = tmp_path / "raw pickle.pt"  # a legacy (non-zip) pickle file
    p.write_bytes(pickle.dumps(MarkerPayload(marker)))
    with pytest.raises(ModelError) as e:
        _load_model(p)
    assert names(e, p) and not marker.exists()


# ======================================================================= config files

SYNTAX_CASES = {
    "bad.json": b'{"a": 1,,}',
    "bad.toml": b"a = = 1\n[x",
    "deep.json": b"[" * 100_000 + b"]" * 100_000,
    "deep.toml": b"a = " + b"[" * 100_000 + b"]" * 100_000,
    "binary.json": b"\xff\xfe\x00\x01garbage",
    "list.json": b"[1, 2]",
}


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = hyloc_main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def commands() -> Iterator[str]:
    yield from sorted(available())


@pytest.mark.parametrize("cmd", list(commands()))
def test_malformed_config_files_give_one_line_naming_the_file(cmd: str, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Malformed JSON/TOML, nesting too deep for the parser (was a RecursionError traceback: fixed in
    common.config.read_config_file), non-UTF-8 bytes, a non-object: exit 1, one line naming the file."""
    for name, data in SYNTAX_CASES.items():
        f = tmp_path / name
        f.write_bytes(data)
        rc, _, err = run_cli(capsys, cmd, *NEEDS.get(cmd, []), "--config", str(f), "--dump-config")
        assert rc == 1 and err.startswith("hyloc: error: ") and err.count("\n") == 1 and str(f) in err, (name, err)


@pytest.mark.parametrize("cmd", list(commands()))
def test_unknown_keys_and_wrong_types_name_the_file_and_key(cmd: str, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """An unknown key (top level, JSON and TOML, inside a section, inside `bus`) and a wrong type for a real key
    taken from the command's own --dump-config (and for a `bus` key): exit 1, one line naming the file and the key.
    Found and fixed: a `bus` section's unknown key was ignored and a wrong type printed pydantic's multi-line text
    (common.bus.BusConfig); the router ignored every key outside `bus`; gp train printed pydantic's text; sim
    named "command line" instead of the file."""
    argv = [cmd, *NEEDS.get(cmd, [])]
    rc, out, _ = run_cli(capsys, *argv, "--dump-config")
    assert rc == 0
    cfg = json.loads(out)
    given = set(argv)  # a flag's value wins over the file: take a key the command line left alone
    scalar = next((k for k, v in cfg.items()
                   if k != "bus" and isinstance(v, bool | int | float | str) and str(v) not in given), None)
    section = next((k for k, v in cfg.items() if k != "bus" and isinstance(v, dict)), None)
    cases: dict[str, tuple[str, str]] = {
        "unknown.json": (json.dumps({"zzz_unknown": 1}), "zzz_unknown"),
        "unknown.toml": ("zzz_unknown = 1\n", "zzz_unknown"),
    }
    if scalar is not None:  # the router's only settings are its bus section
        cases["wrong_type.json"] = (json.dumps({scalar: {"not": "a scalar"}}), scalar)
    if section is not None:
        cases["nested_unknown.json"] = (json.dumps({section: {"zzz_unknown": 1}}), "zzz_unknown")
    if "bus" in cfg:
        cases["bus_unknown.json"] = (json.dumps({"bus": {"zzz_unknown": 1}}), "zzz_unknown")
        cases["bus_unknown.toml"] = ("[bus]\nzzz_unknown = 1\n", "zzz_unknown")
        cases["bus_wrong_type.json"] = (json.dumps({"bus": {"max_message_bytes": "big"}}), "max_message_bytes")
    for name, (text, key) in cases.items():
        f = tmp_path / name
        f.write_text(text)
        rc, _, err = run_cli(capsys, *argv, "--config", str(f), "--dump-config")
        assert rc == 1 and err.count("\n") == 1 and str(f) in err and key in err, (name, err)

