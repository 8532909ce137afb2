"""Security of the bus (issue 11): nothing listens beyond loopback by default; the secured deployment
(config/zenoh/router_secure.json5 + service_secure.json5) lets in only sessions that log in, and its access control
lets only the `hyloc` user publish under hyloc/**; TLS across machines (router_tls.json5 + service_tls.json5) runs
with a throwaway CA made here by openssl.

Sockets are read from /proc: /proc/<pid>/fd names each socket's inode, /proc/net/{tcp,tcp6,udp,udp6} its local
address and state (Linux only, no extra dependency).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from common import topics
from common.bus import PASSWORD_ENV, BusConfig, bus_config_from_args, zenoh_config
from common.errors import ConfigError
from common.messages import PoseEstimate, PoseStamped
from common.recording import read_recording
from tests.support.procs import REPO, Proc, free_port, hyloc, router

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not Path("/proc/net/tcp").is_file(), reason="reads sockets from Linux /proc")]

REGRESSION = REPO / "recordings" / "regression"
MAP = REGRESSION / "tiny_map.npz"
MODEL = REGRESSION / "tiny_gp.pt"
RECORDING = REGRESSION / "tiny_pose.mcap"  # 21 scans, 421 odometry messages in 2 s of sensor time
ZENOH_DIR = REPO / "config" / "zenoh"
POSE_KEY = topics.key(topics.MCL_POSE)
EVIL = b"not a pose: from a session that must not publish"
TCP_LISTEN = "0A"  # /proc/net/tcp state of a listening socket


# ------------------------------------------------------------------ sockets from /proc
@dataclass(frozen=True)
class Sock:
    proto: str  # tcp, tcp6, udp, udp6
    local: str  # address as ipaddress text
    port: int
    remote: str
    state: str  # /proc/net/tcp state in hex (0A listen, 01 established)

    @property
    def listening(self) -> bool:  # a bound UDP socket receives from anyone: counted as listening
        return self.state == TCP_LISTEN or (self.proto.startswith("udp") and self.remote in ("0.0.0.0", "::"))

    @property
    def loopback(self) -> bool:
        a = ipaddress.ip_address(self.local)
        if isinstance(a, ipaddress.IPv6Address) and a.ipv4_mapped is not None:
            a = a.ipv4_mapped
        return a.is_loopback


def _addr(hexaddr: str) -> tuple[str, int]:
    """'0100007F:1F90' -> ('127.0.0.1', 8080): /proc/net stores each 32-bit word in host (little-endian) order."""
    h, p = hexaddr.split(":")
    raw = b"".join(bytes.fromhex(h[i:i + 8])[::-1] for i in range(0, len(h), 8))
    return str(ipaddress.ip_address(raw)), int(p, 16)


def sockets_of(pid: int) -> list[Sock]:
    """Every inet socket the process holds (all its threads share the fd table)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:  # closed meanwhile
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes:
                (local, port), (remote, _) = _addr(f[1]), _addr(f[2])
                out.append(Sock(proto, local, port, remote, f[3]))
    return out


def poll(what: str, cond: Callable[[], bool], timeout: float, *procs: Proc) -> None:
    """Wait until cond() is true (polled), else fail with the processes' output."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.2)
    raise AssertionError(f"{what} not within {timeout} s\n" + "\n".join(f"--- {p.name}:\n{p.output()[-2000:]}"
                                                                         for p in procs))


def start_pose(recording: Path) -> str:
    """X,Y,Z,YAW of the recording's first ground truth (mcl --init pose)."""
    gt = next(PoseStamped.decode(m.payload) for m in read_recording(recording) if m.key.endswith("/ground_truth"))
    x, y, z = (float(v) for v in gt.T_map_base.position)
    return f"{x!r},{y!r},{z!r},{gt.T_map_base.yaw()!r}"


@contextmanager
def stopped_at_exit(*procs: Proc) -> Iterator[None]:
    try:
        yield
    finally:
        for p in procs:
            p.kill()


# ------------------------------------------------------------------ loopback by default
def test_default_configuration_listens_on_loopback_only(tmp_path: Path) -> None:
    """Every long-running service with its default configuration (only the rendezvous port is private to the
    test, on loopback like the default 7447): each holds listening sockets, and every socket it holds, listening,
    connected or UDP, is on a loopback address."""
    port = free_port()
    dump = subprocess.run([sys.executable, "-m", "services.cli", "router", "--dump-config"], cwd=REPO,
                          capture_output=True, text=True, timeout=60, env={**os.environ, "HYLOC_CONNECT": ""})
    assert json.loads(dump.stdout)["bus"]["listen"] == ["tcp/127.0.0.1:7447"], dump.stdout + dump.stderr
    r = router(port)
    procs = {
        "router": r,
        "record": hyloc("record", "-o", str(tmp_path / "rec.mcap"), port=port),
        "bev": hyloc("bev", port=port),
        "gp serve": hyloc("gp", "serve", "--model", str(MODEL), "--map", str(MAP), port=port, name="gp serve"),
        "mcl": hyloc("mcl", "--map", str(MAP), "--init", "pose", "--pose", start_pose(RECORDING), port=port),
        "replay": hyloc("replay", "mcap", str(RECORDING), "--loop", "--no-progress", port=port),
        # --port 0: the default 8765 may be taken by another test on this machine; the host is the default
        "foxglove": hyloc("foxglove", "--port", "0", port=port),
        "status": hyloc("status", "--watch", "--window", "1", port=port),
    }
    started = {"record": "recorder: recording", "bev": "bev: ", "gp serve": "gp serve: model", "mcl": "mcl: init",
               "replay": "replayer: ", "foxglove": "foxglove: serving",
               "status": "record"}  # its table lists the recorder
    with stopped_at_exit(*procs.values()):
        for name, text in started.items():
            procs[name].wait_for(text, timeout=180)
        ws = re.search(r"serving ws://([^:]+):(\d+)", procs["foxglove"].output())
        assert ws is not None and ws.group(1) == "127.0.0.1", procs["foxglove"].output()
        # the Zenoh listener of every service and the bridge's WebSocket are open by now
        poll("a listening socket in every process",
             lambda: all(any(s.listening for s in sockets_of(p.p.pid)) for p in procs.values()), 60,
             *procs.values())
        found = {name: sockets_of(p.p.pid) for name, p in procs.items()}
        for name, p in procs.items():
            assert p.p.poll() is None, f"{name} exited:\n{p.output()}"
        beyond = {name: [s for s in socks if not s.loopback] for name, socks in found.items()}
        assert not any(beyond.values()), f"sockets beyond loopback: {beyond}"
        listening = {name: sorted({f"{s.proto} {s.local}:{s.port}" for s in socks if s.listening})
                     for name, socks in found.items()}
        assert f"tcp 127.0.0.1:{port}" in listening["router"], listening
        assert f"tcp 127.0.0.1:{ws.group(2)}" in listening["foxglove"], listening
        print("listening sockets:", json.dumps(listening, sort_keys=True))
        print("sockets held:", {name: len(socks) for name, socks in found.items()})


# ------------------------------------------------------------------ the secured deployment
@dataclass
class Creds:
    users: Path  # the router's dictionary
    password: dict[str, str]
    password_file: dict[str, Path]


@pytest.fixture
def creds(tmp_path: Path) -> Creds:
    pw = {"hyloc": os.urandom(12).hex(), "viewer": os.urandom(12).hex()}
    users = tmp_path / "zenoh_users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    files = {}
    for u, p in pw.items():
        files[u] = tmp_path / f"{u}.password"
        files[u].write_text(p + "\n")
    for f in (users, *files.values()):
        f.chmod(0o600)
    return Creds(users, pw, files)


def client(port: int, *, user: str | None = None, password: str | None = None, mode: str = "client",
           bus_config: Path = ZENOH_DIR / "service_secure.json5") -> zenoh.Session:
    """A session of this test built the way hyloc builds one (common.bus), from the shipped service config."""
    cfg = BusConfig.model_validate({"bus_config": str(bus_config), "connect": [f"tcp/127.0.0.1:{port}"],
                                    "mode": mode, "listen": [], "user": user})
    saved = os.environ.pop(PASSWORD_ENV, None)
    if password is not None:  # as a service gets it: from the environment, never in the config
        os.environ[PASSWORD_ENV] = password
    try:
        conf = zenoh_config(cfg)
    finally:
        os.environ.pop(PASSWORD_ENV, None)
        if saved is not None:
            os.environ[PASSWORD_ENV] = saved
    conf.insert_json5("connect/timeout_ms", "0")  # fail now rather than wait for a router that refuses us
    return zenoh.open(conf)


def secure_router(port: int, creds: Creds, bus_config: str = "router_secure.json5", *extra: str) -> Proc:
    p = hyloc("router", "--bus-config", str(ZENOH_DIR / bus_config), "--dictionary-file", str(creds.users),
              "--listen", f"tcp/127.0.0.1:{port}", *extra, port=port, env={"HYLOC_CONNECT": ""}, name="router")
    p.wait_for("router: listening")
    assert "authentication on, access control on" in p.output(), p.output()
    return p


def test_secured_bus_lets_in_only_logged_in_sessions_and_only_hyloc_publishes(tmp_path: Path, creds: Creds) -> None:
    """Router with router_secure.json5; recorder and mcl with service_secure.json5 logged in as `hyloc`; the
    replayer feeds a recording. Meanwhile: a session without credentials (peer and client), one with a wrong
    password, and the read-only `viewer` try to listen and to publish poses on hyloc/robot0/mcl/pose."""
    port = free_port()
    r = secure_router(port, creds)
    env = {"ZENOH_CONFIG": str(ZENOH_DIR / "service_secure.json5"), "HYLOC_ZENOH_USER": "hyloc",
           "HYLOC_ZENOH_PASSWORD_FILE": str(creds.password_file["hyloc"])}
    out = tmp_path / "secure.mcap"
    rec = hyloc("record", "-o", str(out), port=port, env=env)
    mcl = hyloc("mcl", "--map", str(MAP), "--init", "pose", "--pose", start_pose(RECORDING), port=port, env=env)
    with stopped_at_exit(rec, mcl, r):
        rec.wait_for("recorder: recording", timeout=120)
        mcl.wait_for("mcl: init", timeout=180)
        # services in client mode listen on nothing: no one can link to them around the router
        for p in (rec, mcl):
            socks = sockets_of(p.p.pid)
            assert socks and not any(s.listening for s in socks), (p.name, socks)
            assert all(s.loopback and s.state == "01" for s in socks), (p.name, socks)

        for user, password in ((None, None), ("hyloc", "wrong-" + creds.password["hyloc"]),
                               ("intruder", creds.password["hyloc"])):
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                client(port, user=user, password=password)
        anon = client(port, mode="peer")  # a peer opens anyway and keeps trying: it must get nowhere
        viewer = client(port, user="viewer", password=creds.password["viewer"])
        hyloc_side = client(port, user="hyloc", password=creds.password["hyloc"])
        got: dict[str, list[bytes]] = {"anon": [], "viewer": [], "hyloc": []}
        lock = threading.Lock()

        def keep(name: str) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                with lock:
                    got[name].append(sample.payload.to_bytes())
            return cb

        subs = [anon.declare_subscriber(topics.ALL_KEYS, keep("anon")),
                viewer.declare_subscriber(POSE_KEY, keep("viewer")),
                hyloc_side.declare_subscriber(POSE_KEY, keep("hyloc"))]
        try:
            poll("the hyloc subscriber reaches mcl", lambda: any(
                str(x.ok.key_expr).endswith("/mcl") for x in hyloc_side.get(topics.INFO_ALL, timeout=2) if x.ok),
                60, mcl, r)
            rep = hyloc("replay", "mcap", str(RECORDING), "--topics", f"hyloc/*/{topics.LIDAR_POINTS}",
                        f"hyloc/*/{topics.ODOM}", "--rate", "0.5", "--no-progress", port=port, env=env)
            evil_puts = 0
            while rep.p.poll() is None:  # publish while the real poses flow
                anon.put(POSE_KEY, EVIL)
                viewer.put(POSE_KEY, EVIL)
                evil_puts += 2
                time.sleep(0.05)
            assert rep.wait(30) == 0, rep.output()
            poll("21 poses at the hyloc subscriber", lambda: len(got["hyloc"]) >= 21, 60, mcl)
            viewer_info = [str(x.ok.key_expr) for x in viewer.get(topics.INFO_ALL, timeout=3) if x.ok]
            viewer_reset = [x for x in viewer.get(topics.key(topics.MCL_RESET), timeout=3) if x.ok]
            anon_info = [x for x in anon.get(topics.INFO_ALL, timeout=2) if x.ok]
            anon_alive = [x for x in anon.liveliness().get(topics.ALIVE_ALL, timeout=2) if x.ok]
        finally:
            for s in subs:
                s.undeclare()
            for sess in (anon, viewer, hyloc_side):
                sess.close()
        assert mcl.stop(signal.SIGINT) == 0, mcl.output()
        assert rec.stop(signal.SIGINT) == 0, rec.output()

    with lock:
        hyloc_got, viewer_got, anon_got = list(got["hyloc"]), list(got["viewer"]), list(got["anon"])
    poses = [PoseEstimate.decode(b) for b in hyloc_got]  # every one a real pose: nothing of the intruders
    assert len(poses) == 21 and EVIL not in hyloc_got, (len(poses), evil_puts)
    # receives nothing, learns nothing (a session's own puts reach its own subscribers, in process)
    assert [b for b in anon_got if b != EVIL] == [] and anon_info == [] and anon_alive == []
    assert [b for b in viewer_got if b != EVIL] == hyloc_got  # the viewer reads (its own puts stay local)
    assert any(k.endswith("/mcl") for k in viewer_info) and viewer_reset == []  # may ask info, never reset
    recorded = [m for m in read_recording(out)]
    by_key: dict[str, int] = {}
    for m in recorded:
        by_key[m.key.split("/", 2)[2]] = by_key.get(m.key.split("/", 2)[2], 0) + 1
    assert EVIL not in {m.payload for m in recorded}
    assert by_key.get("mcl/pose") == 21 and by_key.get("lidar/points") == 21 and by_key.get("odom") == 421, by_key
    print(f"secured bus: {evil_puts} intruder puts, 0 delivered; hyloc subscriber {len(poses)} poses; recorder "
          f"{by_key}; viewer {len(viewer_got) - viewer_got.count(EVIL)} poses, reset replies {len(viewer_reset)}")


# ------------------------------------------------------------------ configuration refusals
def _bus_args(**kw: object) -> argparse.Namespace:
    return argparse.Namespace(**{k: kw.get(k) for k in ("mode", "connect", "listen", "bus_config", "cfg", "robot",
                                                        "user", "password_file", "dictionary_file")})


def test_secured_settings_refuse_what_would_leak(tmp_path: Path, creds: Creds, monkeypatch: pytest.MonkeyPatch
                                                 ) -> None:
    """A logged-in peer that listens without a dictionary (others could link to it unauthenticated) is refused;
    a password in --cfg is refused (ps and --dump-config show it); a user without a password is refused;
    --dump-config never prints the password."""
    for k in ("HYLOC_ZENOH_USER", "HYLOC_ZENOH_PASSWORD", "HYLOC_ZENOH_PASSWORD_FILE", "ZENOH_CONFIG",
              "HYLOC_LISTEN", "HYLOC_CONNECT"):
        monkeypatch.delenv(k, raising=False)
    pwf = str(creds.password_file["hyloc"])
    peer = bus_config_from_args(_bus_args(user="hyloc", password_file=pwf))
    with pytest.raises(ConfigError, match=r"peer mode listening on \['tcp/127.0.0.1:0'\] without a dictionary"):
        zenoh_config(peer)
    zenoh_config(bus_config_from_args(_bus_args(user="hyloc", password_file=pwf, mode="client")))
    zenoh_config(bus_config_from_args(_bus_args(user="hyloc", password_file=pwf,
                                                dictionary_file=str(creds.users))))
    with pytest.raises(ConfigError, match="expected no password on the command line"):
        bus_config_from_args(_bus_args(cfg=['transport/auth/usrpwd/password:"x"']))
    with pytest.raises(ConfigError, match="expected a password from --password-file or \\$HYLOC_ZENOH_PASSWORD"):
        zenoh_config(bus_config_from_args(_bus_args(user="hyloc", mode="client")))
    with pytest.raises(ConfigError, match="expected a user to go with it"):
        zenoh_config(bus_config_from_args(_bus_args(password_file=pwf, mode="client")))
    with pytest.raises(ConfigError, match=r"nowhere\.password: cannot read"):
        zenoh_config(bus_config_from_args(_bus_args(user="hyloc", mode="client",
                                                    password_file=str(tmp_path / "nowhere.password"))))
    dump = subprocess.run([sys.executable, "-m", "services.cli", "bev", "--dump-config", "--user", "hyloc",
                           "--password-file", pwf, "--bus-config", str(ZENOH_DIR / "service_secure.json5")],
                          cwd=REPO, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "HYLOC_ZENOH_PASSWORD": creds.password["viewer"]})
    assert dump.returncode == 0, dump.stderr
    bus = json.loads(dump.stdout)["bus"]
    assert bus["user"] == "hyloc" and bus["password_file"] == pwf
    assert creds.password["hyloc"] not in dump.stdout and creds.password["viewer"] not in dump.stdout


def test_shipped_router_configs_share_one_access_control_list() -> None:
    """router_tls.json5 repeats router_secure.json5's ACL (JSON5 has no include): they must not drift apart."""
    acl = {f: zenoh.Config.from_file(str(ZENOH_DIR / f)).get_json("access_control")
           for f in ("router_secure.json5", "router_tls.json5")}
    assert acl["router_secure.json5"] == acl["router_tls.json5"]
    assert json.loads(acl["router_secure.json5"])["default_permission"] == "deny"


# ------------------------------------------------------------------ TLS
def _openssl(*args: str, cwd: Path) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def make_ca_and_cert(d: Path, name: str) -> tuple[Path, Path, Path]:
    """A throwaway CA and a router certificate it signs for localhost/127.0.0.1 (the README's recipe)."""
    d.mkdir()
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", f"/CN={name} test CA",
             "-keyout", "ca.key", "-out", "ca.crt", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=localhost", "-keyout", "router.key",
             "-out", "router.csr", cwd=d)
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "2", "-extfile", "san.ext", "-out", "router.crt", cwd=d)
    return d / "ca.crt", d / "router.crt", d / "router.key"


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_tls_router_and_clients_on_loopback(tmp_path: Path, creds: Creds, monkeypatch: pytest.MonkeyPatch) -> None:
    """`hyloc router` with router_tls.json5 (TLS + login + ACL) and two services' sessions from service_tls.json5:
    a pose goes from one to the other over TLS; a client trusting another CA, and a plain-TCP client, get no
    session."""
    ca, crt, key = make_ca_and_cert(tmp_path / "tls", "hyloc")
    other_ca, _, _ = make_ca_and_cert(tmp_path / "other", "other")
    port = free_port()
    p = hyloc("router", "--bus-config", str(ZENOH_DIR / "router_tls.json5"), "--dictionary-file", str(creds.users),
              "--listen", f"tls/127.0.0.1:{port}",
              "--cfg", f"transport/link/tls/listen_certificate:{json.dumps(str(crt))}",
              "--cfg", f"transport/link/tls/listen_private_key:{json.dumps(str(key))}", port=port,
              env={"HYLOC_CONNECT": ""}, name="router")
    with stopped_at_exit(p):
        p.wait_for("router: listening")
        assert f"tls/127.0.0.1:{port}" in p.output() and "authentication on, access control on" in p.output()
        poll("the router's TLS listener", lambda: any(s.listening and s.port == port for s in sockets_of(p.p.pid)),
             30, p)
        monkeypatch.setenv("HYLOC_ZENOH_PASSWORD", creds.password["hyloc"])

        def tls_session(root_ca: Path, endpoint: str = f"tls/localhost:{port}") -> zenoh.Session:
            trust = f"transport/link/tls/root_ca_certificate:{json.dumps(str(root_ca))}"
            cfg = BusConfig.model_validate({"bus_config": str(ZENOH_DIR / "service_tls.json5"), "user": "hyloc",
                                            "connect": [endpoint], "cfg": [trust, "connect/timeout_ms:0"]})
            return zenoh.open(zenoh_config(cfg))

        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            tls_session(other_ca)  # the router's certificate is not of the CA this client trusts
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            tls_session(ca, f"tcp/127.0.0.1:{port}")  # clear text to a TLS port
        a, b = tls_session(ca), tls_session(ca)
        got: list[bytes] = []
        sub = b.declare_subscriber(POSE_KEY, lambda s: got.append(s.payload.to_bytes()))
        try:
            deadline = time.monotonic() + 20
            while not got and time.monotonic() < deadline:
                a.put(POSE_KEY, b"over tls")
                time.sleep(0.1)
        finally:
            sub.undeclare()
            a.close()
            b.close()
        assert got and got[0] == b"over tls"
        assert p.stop(signal.SIGINT) == 0, p.output()
