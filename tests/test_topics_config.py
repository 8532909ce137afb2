"""Key expressions (common.topics), service config files (common.config) and the bus configuration
from flags, env and files (common.bus): precedence, validation, and errors that name the culprit."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import zenoh
from pydantic import Field

from common import topics
from common.bus import (
    DEFAULT_LISTEN,
    DEFAULT_ROUTER,
    BusConfig,
    add_bus_arguments,
    bus_config_from_args,
    zenoh_config,
)
from common.config import ServiceConfig, build_config, dump_config, read_config_file
from common.errors import ConfigError

# ---------------------------------------------------------------- topics


def test_keys_and_prefix() -> None:
    assert topics.key(topics.LIDAR_POINTS) == "hyloc/robot0/lidar/points"
    assert topics.key(topics.ODOM, "r2") == "hyloc/r2/odom"
    assert topics.key(topics.GP_SEED, "robot_7-b") == "hyloc/robot_7-b/gp/seed"
    assert topics.prefix() == "hyloc/robot0"
    assert topics.ALL_KEYS == "hyloc/**"
    # every published suffix has a schema
    assert set(topics.SCHEMA_OF) == {topics.LIDAR_POINTS, topics.ODOM, topics.GROUND_TRUTH, topics.BEV,
                                     topics.GP_SEED, topics.MCL_POSE, topics.MCL_PARTICLES, topics.TF_MAP_ODOM,
                                     topics.REPLAY_STATUS}


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "@alive", "robot 1", "r$", "r?", "r#", "ü"])
def test_invalid_robot_and_service_names(bad: str) -> None:
    with pytest.raises(ConfigError, match="robot"):
        topics.key(topics.ODOM, bad)
    with pytest.raises(ConfigError, match="robot"):
        topics.alive_key("mcl", bad)
    with pytest.raises(ConfigError, match="service"):
        topics.alive_key(bad)


def test_alive_keys() -> None:
    k = topics.alive_key("mcl")
    assert k == "hyloc/@alive/robot0/mcl"
    assert topics.parse_alive_key(k) == ("robot0", "mcl")
    assert topics.parse_alive_key(topics.alive_key("bev", "r2")) == ("r2", "bev")
    for other in ("hyloc/robot0/mcl/pose", "hyloc/@alive/robot0", "hyloc/@alive/robot0/mcl/x",
                  "other/@alive/robot0/mcl", "hyloc/@dead/robot0/mcl", ""):
        assert topics.parse_alive_key(other) is None


def test_suffix_of() -> None:
    assert topics.suffix_of("hyloc/robot0/lidar/points") == ("robot0", "lidar/points")
    assert topics.suffix_of(topics.key(topics.MCL_POSE, "r9")) == ("r9", "mcl/pose")
    for other in ("hyloc/@alive/robot0/mcl", "hyloc/robot0", "hyloc", "other/robot0/odom", ""):
        assert topics.suffix_of(other) is None


@pytest.mark.parametrize(("expr", "key", "want"), [
    ("hyloc/**", "hyloc/robot0/lidar/points", True),
    ("hyloc/**", "hyloc", True),  # ** matches zero chunks
    ("hyloc/**/points", "hyloc/points", True),
    ("hyloc/**/points", "hyloc/robot0/lidar/points", True),
    ("**", "hyloc/robot0/odom", True),
    ("hyloc/*/odom", "hyloc/robot0/odom", True),
    ("hyloc/*/odom", "hyloc/robot0/x/odom", False),
    ("hyloc/*/lidar/**", "hyloc/robot0/lidar", True),
    ("hyloc/*/lidar/**", "hyloc/robot0/lidarx", False),
    ("hyloc/robot0/odom", "hyloc/robot0/odom", True),
    ("hyloc/robot0/odom", "hyloc/robot1/odom", False),
    ("hyloc/robot0/odom", "hyloc/robot0/odom/x", False),
    ("hyloc/*", "hyloc", False),
    ("hyloc/*", "hyloc/@alive", False),  # * never matches a verbatim @ chunk
    ("hyloc/@alive/**", "hyloc/@alive/robot0/mcl", True),
    ("hyloc/**/odom", "hyloc/robot0/gp/seed", False),
])
def test_key_matches(expr: str, key: str, want: bool) -> None:
    assert topics.key_matches(expr, key) is want
    # and it agrees with Zenoh itself
    assert zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) is want


@pytest.mark.parametrize(("expr", "key"), [
    ("hyloc/**", "hyloc/@alive/robot0/mcl"),
    ("**", "hyloc/@alive/robot0/mcl"),
    ("**/mcl", "hyloc/@alive/robot0/mcl"),
])
def test_double_star_never_matches_verbatim_chunks(expr: str, key: str) -> None:
    """Zenoh: a chunk starting with '@' matches only itself, so `hyloc/**` (the recorder's and replay's
    default) never picks up liveliness keys. key_matches must agree with Zenoh here too."""
    assert zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) is False
    assert topics.key_matches(expr, key) is False


# ---------------------------------------------------------------- service config files
class DemoConfig(ServiceConfig):
    rate_hz: float = Field(10.0, gt=0)
    name: str = "demo"
    keys: list[str] = Field(default_factory=lambda: ["hyloc/**"])


def test_build_config_defaults_file_and_overrides(tmp_path: Path) -> None:
    assert build_config(DemoConfig) == DemoConfig()
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"rate_hz": 2.5, "keys": ["a/b"]}))
    cfg = build_config(DemoConfig, js)
    assert (cfg.rate_hz, cfg.name, cfg.keys) == (2.5, "demo", ["a/b"])
    toml = tmp_path / "c.toml"
    toml.write_text('rate_hz = 4\nname = "from-toml"\n')
    cfg = build_config(DemoConfig, toml, {"name": "flag", "rate_hz": None})  # None = flag not given
    assert (cfg.rate_hz, cfg.name) == (4.0, "flag")
    # the dump is JSON that builds the same config back
    dumped = tmp_path / "dump.json"
    dumped.write_text(dump_config(cfg))
    assert build_config(DemoConfig, dumped) == cfg


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_unknown_key_names_file_and_key(tmp_path: Path, suffix: str) -> None:
    p = tmp_path / f"bad{suffix}"
    p.write_text('{"rate_hz": 1, "ratehz": 2}' if suffix == ".json" else "rate_hz = 1\nratehz = 2\n")
    with pytest.raises(ConfigError, match=rf"{p.name}.*ratehz: Extra inputs are not permitted"):
        build_config(DemoConfig, p)


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_wrong_type_names_file_and_key(tmp_path: Path, suffix: str) -> None:
    p = tmp_path / f"bad{suffix}"
    p.write_text('{"rate_hz": "fast"}' if suffix == ".json" else 'rate_hz = "fast"\n')
    with pytest.raises(ConfigError, match=rf"{p.name}: invalid DemoConfig: rate_hz: .*'fast'"):
        build_config(DemoConfig, p)
    p.write_text('{"rate_hz": -1}' if suffix == ".json" else "rate_hz = -1\n")
    with pytest.raises(ConfigError, match=r"rate_hz: Input should be greater than 0"):
        build_config(DemoConfig, p)


def test_bad_override_names_the_command_line() -> None:
    with pytest.raises(ConfigError, match=r"command line: invalid DemoConfig: rate_hz"):
        build_config(DemoConfig, None, {"rate_hz": 0})


def test_unreadable_or_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"missing\.json: cannot read config file"):
        build_config(DemoConfig, tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="cannot read config file"):
        build_config(DemoConfig, tmp_path)  # a directory
    p = tmp_path / "broken.json"
    p.write_text('{"rate_hz": ')
    with pytest.raises(ConfigError, match=r"broken\.json: not valid JSON"):
        build_config(DemoConfig, p)
    t = tmp_path / "broken.toml"
    t.write_text("rate_hz = = 1")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML"):
        build_config(DemoConfig, t)
    a = tmp_path / "list.json"
    a.write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"list\.json: expected a JSON/TOML object at the top level, found list"):
        read_config_file(a)


def test_non_utf8_config_file_raises_config_error(tmp_path: Path) -> None:
    """A binary file given as --config must be a ConfigError naming it, not a UnicodeDecodeError traceback."""
    p = tmp_path / "binary.json"
    p.write_bytes(b"\xff\xfe{\x00\x80")
    with pytest.raises(ConfigError, match=r"binary\.json"):
        build_config(DemoConfig, p)


# ---------------------------------------------------------------- bus configuration
def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(list(argv))


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for k in ("HYLOC_CONNECT", "HYLOC_LISTEN", "ZENOH_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    return monkeypatch


def test_bus_defaults(clean_env: pytest.MonkeyPatch) -> None:
    bc = bus_config_from_args(_args())
    assert bc == BusConfig()
    assert (bc.mode, bc.connect, bc.listen, bc.bus_config, bc.cfg, bc.robot) == (
        "peer", [DEFAULT_ROUTER], [DEFAULT_LISTEN], None, [], "robot0")
    assert DEFAULT_ROUTER == "tcp/127.0.0.1:7447" and DEFAULT_LISTEN.startswith("tcp/127.0.0.1:")


def test_env_overrides_defaults_and_flags_override_env(clean_env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    clean_env.setenv("HYLOC_CONNECT", "tcp/127.0.0.1:9000, tcp/127.0.0.1:9001")
    clean_env.setenv("HYLOC_LISTEN", "tcp/127.0.0.1:9100")
    clean_env.setenv("ZENOH_CONFIG", str(tmp_path / "env.json5"))
    bc = bus_config_from_args(_args())
    assert bc.connect == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"]
    assert bc.listen == ["tcp/127.0.0.1:9100"]
    assert bc.bus_config == str(tmp_path / "env.json5")
    bc = bus_config_from_args(_args("--connect", "tcp/127.0.0.1:9200", "--connect", "udp/127.0.0.1:9201",
                                    "--listen", "tcp/127.0.0.1:9300", "--bus-config", "flag.json5",
                                    "--mode", "client", "--robot", "r2", "--cfg", "a:1"))
    assert bc.connect == ["tcp/127.0.0.1:9200", "udp/127.0.0.1:9201"]
    assert bc.listen == ["tcp/127.0.0.1:9300"]
    assert (bc.bus_config, bc.mode, bc.robot, bc.cfg) == ("flag.json5", "client", "r2", ["a:1"])


def test_caller_defaults_sit_between_builtin_defaults_and_env(clean_env: pytest.MonkeyPatch) -> None:
    # what `hyloc router` does: its own defaults, which env and flags still override
    bc = bus_config_from_args(_args(), mode="router", listen=["tcp/127.0.0.1:7447"], connect=[])
    assert (bc.mode, bc.listen, bc.connect) == ("router", ["tcp/127.0.0.1:7447"], [])
    clean_env.setenv("HYLOC_LISTEN", "tcp/127.0.0.1:7500")
    bc = bus_config_from_args(_args(), mode="router", listen=["tcp/127.0.0.1:7447"], connect=[])
    assert bc.listen == ["tcp/127.0.0.1:7500"]
    bc = bus_config_from_args(_args("--listen", "tcp/127.0.0.1:7600"), mode="router",
                              listen=["tcp/127.0.0.1:7447"], connect=[])
    assert bc.listen == ["tcp/127.0.0.1:7600"]


def test_empty_env_is_ignored(clean_env: pytest.MonkeyPatch) -> None:
    clean_env.setenv("HYLOC_CONNECT", "")
    clean_env.setenv("HYLOC_LISTEN", "")
    bc = bus_config_from_args(_args())
    assert bc.connect == [DEFAULT_ROUTER] and bc.listen == [DEFAULT_LISTEN]


@pytest.mark.parametrize("ep", ["127.0.0.1:7447", "tcp:127.0.0.1:7447", "tcp/", "http/127.0.0.1:80", ""])
def test_bad_endpoints_raise_config_error(clean_env: pytest.MonkeyPatch, ep: str) -> None:
    with pytest.raises(ConfigError, match="--connect: expected an endpoint"):
        bus_config_from_args(_args("--connect", ep))
    with pytest.raises(ConfigError, match="--listen: expected an endpoint"):
        bus_config_from_args(_args("--listen", ep))
    if ep:
        clean_env.setenv("HYLOC_CONNECT", ep)
        with pytest.raises(ConfigError, match="expected an endpoint"):
            bus_config_from_args(_args())


def test_bad_robot_and_mode(clean_env: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match="--robot"):
        bus_config_from_args(_args("--robot", "a/b"))
    with pytest.raises(ConfigError, match="--mode"):
        bus_config_from_args(_args(), mode="broker")
    with pytest.raises(SystemExit):  # argparse refuses an unknown --mode itself
        _args("--mode", "broker")


def _get(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def test_zenoh_config_from_defaults_and_flags(clean_env: pytest.MonkeyPatch) -> None:
    conf = zenoh_config(bus_config_from_args(_args()))
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "connect/endpoints") == [DEFAULT_ROUTER]
    assert _get(conf, "listen/endpoints") == [DEFAULT_LISTEN]
    assert _get(conf, "scouting/multicast/enabled") is False
    conf = zenoh_config(bus_config_from_args(_args(
        "--mode", "client", "--connect", "tcp/127.0.0.1:9000", "--listen", "tcp/127.0.0.1:9001",
        "--cfg", "scouting/multicast/enabled:true", "--cfg", 'id:"a1b2c3d4"')))
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9000"]
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9001"]
    assert _get(conf, "scouting/multicast/enabled") is True
    assert _get(conf, "id") == "a1b2c3d4"


@pytest.mark.parametrize(("item", "match"), [
    ("no-colon", "--cfg: expected KEY:VALUE"),
    (":true", "--cfg: expected KEY:VALUE"),
    ("mode:not-json5", "--cfg mode: Zenoh rejected"),
    ("no/such/key:1", "--cfg no/such/key: Zenoh rejected"),
    ("scouting/multicast/enabled:42", "--cfg scouting/multicast/enabled: Zenoh rejected"),
])
def test_bad_cfg_raises_config_error(clean_env: pytest.MonkeyPatch, item: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        zenoh_config(bus_config_from_args(_args("--cfg", item)))


def test_missing_or_invalid_bus_config_file(clean_env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    missing = tmp_path / "nope.json5"
    with pytest.raises(ConfigError, match=r"nope\.json5: Zenoh config file not found"):
        zenoh_config(bus_config_from_args(_args("--bus-config", str(missing))))
    clean_env.setenv("ZENOH_CONFIG", str(tmp_path / "from-env.json5"))
    with pytest.raises(ConfigError, match=r"from-env\.json5: Zenoh config file not found"):
        zenoh_config(bus_config_from_args(_args()))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match=r"bad\.json5: invalid Zenoh config"):
        zenoh_config(bus_config_from_args(_args("--bus-config", str(bad))))


def _write_zenoh_file(tmp_path: Path) -> Path:
    p = tmp_path / "zenoh.json5"
    p.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] },\n'
                 '  scouting: { multicast: { enabled: true } } }  // a user file')
    return p


def test_bus_config_file_flags_still_override(clean_env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    p = _write_zenoh_file(tmp_path)
    conf = zenoh_config(bus_config_from_args(_args("--bus-config", str(p), "--mode", "peer",
                                                   "--connect", "tcp/127.0.0.1:8111")))
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:8111"]
    # the file replaces the built-in defaults: its multicast setting stands
    assert _get(conf, "scouting/multicast/enabled") is True


def test_bus_config_file_replaces_the_builtin_defaults(clean_env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """common.bus: 'a file (--bus-config or $ZENOH_CONFIG) replaces [the built-in defaults]; then env,
    then flags override'. With no flag or env given, the file's mode and endpoints must stand, not be
    overwritten by BusConfig's defaults (peer, connect tcp/127.0.0.1:7447)."""
    p = _write_zenoh_file(tmp_path)
    conf = zenoh_config(bus_config_from_args(_args("--bus-config", str(p))))
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    clean_env.setenv("ZENOH_CONFIG", str(p))
    clean_env.setenv("HYLOC_LISTEN", "tcp/127.0.0.1:8222")
    conf = zenoh_config(bus_config_from_args(_args()))
    assert _get(conf, "mode") == "client"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:8222"]  # env over the file


def test_overrides_keep_an_explicitly_empty_section_but_not_one_of_flags_not_given() -> None:
    from common.config import merge_overrides

    assert merge_overrides({}, {"yard": {}}) == {"yard": {}}  # "this section, with its defaults"
    assert merge_overrides({}, {"filter": {"init": None, "n_sys2": None}}) == {}  # no flag given: nothing added
    assert merge_overrides({"filter": {"n_sys2": 7}}, {"filter": {"init": "pose", "n_sys1": None}}) == \
        {"filter": {"n_sys2": 7, "init": "pose"}}


def test_deep_update_merges_sections_and_takes_a_files_null() -> None:
    from common.config import deep_update

    base = {"filter": {"n_sys2": 7, "lost_min_score": 0.35, "motion": {"floor_xy": 0.02}}, "seed": 0}
    over = {"filter": {"lost_min_score": None, "motion": {"unlocalised_gain": 4}}, "seed": 3}
    assert deep_update(base, over) == {"filter": {"n_sys2": 7, "lost_min_score": None,
                                                  "motion": {"floor_xy": 0.02, "unlocalised_gain": 4}}, "seed": 3}
    assert base["filter"]["lost_min_score"] == 0.35  # base untouched
    assert deep_update({"a": 1}, {"a": {"b": 2}}) == {"a": {"b": 2}}  # a section replaces a plain value
