"""Every `hyloc` command takes --log-level and --dump-config; the dump is every flag's config, in the
shape --config FILE reads back; cross-field rules fail as ConfigError before any bus opens."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.cli import COMMANDS, available, main

#: the arguments a command needs before --dump-config can print (its subcommand, required inputs)
NEEDS = {
    "replay": ["nclt", "--data", "DIR", "--session", "2012-02-12"],
    "recording": ["info", "FILE.mcap"],
    "map": ["build"],
    "gp": ["train"],
    "evaluate": ["system1"],
    "export": ["tum", "IN.mcap", "--key", "K", "OUT.txt"],
}
BUS_COMMANDS = {"status", "router", "record", "replay", "mcl", "bev", "foxglove"}


@pytest.fixture(autouse=True)
def restore_log_level() -> Iterator[None]:
    root = logging.getLogger()
    level = root.level
    yield
    root.setLevel(level)


def dump(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, object]:
    assert main(list(argv)) == 0
    out: dict[str, object] = json.loads(capsys.readouterr().out)
    return out


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_every_command_takes_log_level_and_dumps_its_config(cmd: str, capsys: pytest.CaptureFixture[str]) -> None:
    if cmd not in available():
        pytest.skip(f"{cmd}: not built in this installation yet")
    logging.getLogger().setLevel(logging.WARNING)
    cfg = dump(capsys, cmd, *NEEDS.get(cmd, []), "--log-level", "debug", "--dump-config")
    assert logging.getLogger().level == logging.DEBUG  # applied once, in run_main, for every command
    if cmd in BUS_COMMANDS:
        assert isinstance(cfg.get("bus"), dict) and "connect" in cfg["bus"]  # type: ignore[operator]


def test_replay_dump_has_every_flag_and_config_file_sets_them(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    base = ["replay", "nclt", "--data", "D", "--session", "2012-02-12"]
    cfg = dump(capsys, *base, "--dump-config")
    for k in ("lockstep", "lockstep_timeout_s", "wait_subscribers_s", "progress", "rate", "loop", "topics"):
        assert k in cfg, k
    assert (cfg["lockstep"], cfg["lockstep_timeout_s"], cfg["wait_subscribers_s"], cfg["progress"]) == \
        (False, 10.0, 5.0, True)
    flags = dump(capsys, *base, "--lockstep", "--lockstep-timeout", "3", "--wait-subscribers", "0",
                 "--no-progress", "--rate", "2", "--dump-config")
    # lockstep paces by the slowest service: the rate is max
    assert (flags["lockstep"], flags["lockstep_timeout_s"], flags["wait_subscribers_s"], flags["progress"],
            flags["rate"]) == (True, 3.0, 0.0, False, None)
    # the dump is a config file: read back, it gives the same config; flags still win over it
    f = tmp_path / "replay.json"
    f.write_text(json.dumps({**flags, "lockstep_timeout_s": 7.5, "bus": {"robot": "r2"}}))
    again = dump(capsys, "replay", "nclt", "--config", str(f), "--dump-config")
    assert again == {**flags, "lockstep_timeout_s": 7.5, "bus": {**flags["bus"], "robot": "r2"}}  # type: ignore[dict-item]
    over = dump(capsys, "replay", "nclt", "--config", str(f), "--lockstep-timeout", "1", "--robot", "r3",
                "--dump-config")
    assert over["lockstep_timeout_s"] == 1.0 and over["bus"]["robot"] == "r3"  # type: ignore[index]


def test_cross_field_rules_fail_before_the_bus_opens(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # no router is running: these fail on the config alone, with exit 1 and a one-line ConfigError
    assert main(["mcl", "--map", "m.npz", "--init", "pose", "--connect", "tcp/127.0.0.1:1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("hyloc: error:") and "--pose" in err and err.count("\n") == 1
    assert main(["replay", "nclt", "--data", "D", "--dump-config"]) == 1
    assert "needs session" in capsys.readouterr().err
    assert main(["replay", "mcap", "--dump-config"]) == 1
    assert "needs file" in capsys.readouterr().err
    cfg = dump(capsys, "mcl", "--init", "pose", "--pose", "1,2,0,0.5", "--particles", "300", "--dump-config")
    assert cfg["filter"]["init"] == "pose" and cfg["filter"]["n_sys2"] == 300  # type: ignore[index]
    assert cfg["pose"] == [1.0, 2.0, 0.0, 0.5]


def test_log_level_is_validated(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["status", "--log-level", "chatty", "--dump-config"])
    assert e.value.code == 2 and "chatty" in capsys.readouterr().err


def test_gt_seeder_flags_are_its_config(capsys: pytest.CaptureFixture[str]) -> None:
    from services.demo.gt_seeder import main as seeder_main

    assert seeder_main(["--world-id", "w:0123", "--sigma-xy", "2", "--sigma-yaw", "0.1", "--seed", "4",
                        "--log-level", "warning", "--dump-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert (cfg["world_id"], cfg["sigma_xy_m"], cfg["sigma_z_m"], cfg["sigma_yaw_rad"], cfg["seed"]) == \
        ("w:0123", 2.0, 0.5, 0.1, 4)
    assert logging.getLogger().level == logging.WARNING
    assert seeder_main(["--connect", "tcp/127.0.0.1:1"]) == 1  # no world id: refused before the bus opens
    assert "world_id" in capsys.readouterr().err


def test_logging_follows_the_current_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    """setup_logging once, then sys.stderr swapped (as between two commands' main() in one process): records go
    to the stderr of the moment, not to the stream the handler was made with (it may be closed by then)."""
    import io
    import sys

    from common.log import get_logger, setup_logging

    setup_logging("INFO")
    first = sys.stderr
    swapped = io.StringIO()
    sys.stderr = swapped
    try:
        get_logger("test").info("to the swapped stream")
    finally:
        sys.stderr = first
    assert "to the swapped stream" in swapped.getvalue()
    assert "to the swapped stream" not in capsys.readouterr().err


def test_a_closed_pipe_is_no_traceback() -> None:
    """`hyloc mcl --dump-config | head -1`: the reader is gone before the dump; one quiet exit, status 141."""
    import os
    import subprocess
    import sys

    r, w = os.pipe()
    os.close(r)  # nobody will read: the first write fails with EPIPE
    try:
        proc = subprocess.run([sys.executable, "-m", "services.cli", "mcl", "--dump-config"], stdout=w,
                              stderr=subprocess.PIPE, text=True, timeout=120, check=False)
    finally:
        os.close(w)
    assert proc.returncode == 141, proc.stderr
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
