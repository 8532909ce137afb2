"""Real processes on a loopback bus: router, recorder, publisher, replayer, status (issue 2).

Every test gets its own router port, starts processes like a user would, and stops them with
signals. Recordings are read back with the `mcap` library itself, not only hyloc's wrapper.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from common.messages import MESSAGE_TYPES, PoseSeed
from common.recording import read_recording, recording_summary
from tests.support.mixed import expected_payloads
from tests.support.procs import Proc, free_port, hyloc, router

pytestmark = pytest.mark.integration

N_MESSAGES = 2000


def publisher(port: int, count: int, *extra: str) -> Proc:
    return Proc([sys.executable, "-m", "tests.support.publisher", "--count", str(count), *extra],
                env={"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}"}, name="publisher")


def payloads_by_key_mcap(path: Path) -> dict[str, list[bytes]]:
    """Read with the mcap library directly, in file order (log time)."""
    out: dict[str, list[bytes]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(message.data)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2,000 mixed messages (200 of them 1 MB clouds) published to a recorder through a router."""
    out = tmp_path_factory.mktemp("rec") / "mixed.mcap"
    port = free_port()
    r = router(port)
    rec = hyloc("record", "-o", str(out), port=port)
    try:
        rec.wait_for("recorder: recording")
        pub = publisher(port, N_MESSAGES)
        assert pub.wait(120) == 0, pub.output()
        assert f"sent {N_MESSAGES}" in pub.output()
        time.sleep(0.5)  # let the last samples cross the router
        assert rec.stop(signal.SIGINT) == 0
        assert "dropped 0" in rec.output(), rec.output()
    finally:
        rec.kill()
        r.stop()
    return out


def test_recording_holds_every_message_byte_identical_in_order(recorded: Path) -> None:
    expected = expected_payloads(N_MESSAGES)
    got = payloads_by_key_mcap(recorded)
    assert set(got) == set(expected)
    for key, payloads in expected.items():
        assert len(got[key]) == len(payloads), key
        assert got[key] == payloads, f"{key}: payloads differ or are out of order"
    # seeds of one and of several components (PoseSeed version 2) are recorded as sent
    seeds = [PoseSeed.decode(b) for b in got["hyloc/robot0/gp/seed"]]
    assert {len(s.components) for s in seeds} == {1, 3}
    clouds = got["hyloc/robot0/lidar/points"]
    assert len(clouds) == 200 and min(len(c) for c in clouds) > 1_000_000


def test_recording_statistics_match_contents(recorded: Path) -> None:
    with open(recorded, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        stats = summary.statistics
        assert stats.message_count == N_MESSAGES
        by_topic: dict[str, int] = {}
        for cid, n in stats.channel_message_counts.items():
            by_topic[summary.channels[cid].topic] = n
        assert by_topic == {k: len(v) for k, v in expected_payloads(N_MESSAGES).items()}
        # one schema record per message type, named hyloc.<Schema>, version in channel metadata
        assert sorted(s.name for s in summary.schemas.values()) == sorted(
            ["hyloc.PointCloud", "hyloc.Odometry", "hyloc.PoseStamped", "hyloc.PoseSeed"])
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id].name.removeprefix("hyloc.")
            assert ch.message_encoding == "msgpack" and ch.metadata["version"] == str(MESSAGE_TYPES[schema].VERSION)
        times = [(m.log_time, m.publish_time) for _s, _c, m in reader.iter_messages(log_time_order=True)]
    assert stats.message_start_time == times[0][0] and stats.message_end_time == times[-1][0]
    assert summary_info_agrees(recorded, stats.message_count)


def summary_info_agrees(path: Path, n: int) -> bool:
    return recording_summary(path)["message_count"] == n


def test_replayed_recording_rerecorded_is_byte_identical(recorded: Path, tmp_path: Path) -> None:
    port = free_port()
    r = router(port)
    again = tmp_path / "again.mcap"
    rec = hyloc("record", "-o", str(again), port=port)
    try:
        rec.wait_for("recorder: recording")
        rep = hyloc("replay", "mcap", str(recorded), "--rate", "max", "--no-progress", port=port)
        assert rep.wait(120) == 0, rep.output()
        assert f"out {N_MESSAGES}" in rep.output()
        time.sleep(0.5)
        assert rec.stop(signal.SIGINT) == 0
    finally:
        rec.kill()
        r.stop()
    first = payloads_by_key_mcap(recorded)
    second = payloads_by_key_mcap(again)
    for key, payloads in first.items():
        assert second.get(key) == payloads, f"{key}: replayed payloads differ"
    # the only extra key is the replayer's own progress
    assert set(second) - set(first) <= {"hyloc/robot0/replay/status"}


def test_sigkilled_recorder_loses_at_most_the_last_second(tmp_path: Path) -> None:
    port = free_port()
    r = router(port)
    broken, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    rec = hyloc("record", "-o", str(broken), port=port)
    pub = None
    try:
        rec.wait_for("recorder: recording")
        pub = publisher(port, 3000, "--rate", "300")
        pub.wait_for("publisher: started")
        time.sleep(3.0)
        killed_at = time.time_ns()
        rec.p.kill()  # SIGKILL: no chance to finish the file
        rec.p.wait(5)
        pub.stop(signal.SIGINT)
    finally:
        rec.kill()
        if pub is not None:
            pub.kill()
        r.stop()
    fix = hyloc("recording", "recover", str(broken), str(fixed), port=port)
    assert fix.wait(60) == 0, fix.output()
    assert "recovered" in fix.output()
    msgs = list(read_recording(fixed))
    assert msgs, "nothing recovered"
    lost_s = (killed_at - msgs[-1].log_time_ns) / 1e9
    assert lost_s <= 1.0, f"the recovered file ends {lost_s:.2f} s before the kill"
    expected = expected_payloads(3000)
    got: dict[str, list[bytes]] = {}
    for m in msgs:
        got.setdefault(m.key, []).append(m.payload)
    for key, payloads in got.items():
        assert payloads == expected[key][: len(payloads)], f"{key}: not a prefix of what was sent"


def test_services_started_before_and_after_the_router_connect(tmp_path: Path) -> None:
    port = free_port()
    out = tmp_path / "order.mcap"
    early = hyloc("record", "-o", str(out), port=port, name="recorder (before router)")
    early.wait_for("recorder: recording")
    time.sleep(1.0)  # the router is not there yet
    r = router(port)
    try:
        pub = publisher(port, 50)  # started after the router
        assert pub.wait(60) == 0, pub.output()
        # The recorder's token and @info answer reach `status` once its retry loop has linked it to the
        # router: on a loaded machine that can take longer than one report's 1-s queries, so ask again.
        deadline, seen = time.monotonic() + 20.0, ""
        while time.monotonic() < deadline:
            status = hyloc("status", "--window", "0.5", port=port)
            assert status.wait(30) == 0, status.output()
            seen = status.output()
            if "robot0/recorder" in seen and "subscribes hyloc/**" in seen:  # token and its hyloc/@info answer
                break
        assert "robot0/recorder" in seen and "subscribes hyloc/**" in seen, seen
        assert early.stop(signal.SIGINT) == 0
    finally:
        early.kill()
        r.stop()
    assert recording_summary(out)["message_count"] == 50


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_every_service_ends_within_two_seconds_of_a_signal(sig: int, recorded: Path, tmp_path: Path) -> None:
    port = free_port()
    r = router(port)
    procs = {
        "recorder": hyloc("record", "-o", str(tmp_path / "x.mcap"), port=port),
        # at a quarter of the recorded speed (~30 MB/s of clouds): a live load, not a throughput test
        "replayer": hyloc("replay", "mcap", str(recorded), "--loop", "--rate", "0.25", "--no-progress",
                          port=port),
        "status": hyloc("status", "--watch", "--window", "0.5", port=port),
    }
    try:
        procs["recorder"].wait_for("recorder: recording")
        procs["replayer"].wait_for("replayer:")
        procs["status"].wait_for("services alive")
        procs["router"] = r
        for name, p in procs.items():
            t0 = time.monotonic()
            rc = p.stop(sig, timeout=2.0)
            took = time.monotonic() - t0
            assert took < 2.0, f"{name} took {took:.2f} s"
            assert rc == 0, f"{name} exit code {rc}: {p.output()[-500:]}"
            if name in ("recorder", "replayer", "router"):
                assert "done:" in p.output(), f"{name} printed no exit summary"
    finally:
        for p in procs.values():
            p.kill()
        r.kill()
