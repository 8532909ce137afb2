"""The Zenoh bus (DESIGN §5): config from flags and env, session lifetime, publishers, non-blocking
subscribers, liveliness tokens, and per-service message counters.

Config precedence: built-in defaults (peer mode, multicast scouting off, connect
tcp/127.0.0.1:7447, listen on an ephemeral loopback port) are used when no Zenoh config file is
given; a file (`--bus-config` or $ZENOH_CONFIG) replaces them; then $HYLOC_CONNECT / $HYLOC_LISTEN,
then `--mode/--connect/--listen`, then `--cfg KEY:VALUE` (JSON5 values) override. Authentication (user/password,
Zenoh's transport/auth/usrpwd) is applied last: `user` and `password_file` (flags or $HYLOC_ZENOH_USER /
$HYLOC_ZENOH_PASSWORD_FILE), else the password in $HYLOC_ZENOH_PASSWORD; `dictionary_file` makes every listener
require a login. README "Deployment and security" and config/zenoh/ show the secured deployment.

Zenoh's own log (a transport closed, a link refused) is silent unless $RUST_LOG is set (e.g. RUST_LOG=warn): it goes
to stdout, where `hyloc status --json` and the --dump-config commands print their output.

Subscriptions never block the Zenoh callback thread: samples go into a bounded in-process queue;
when it is full the sample is dropped and counted (the recorder reports those counts). What the bus itself loses
on the way (a router closes a transport whose receiver stalls past Zenoh's `wait_before_close`, and what it held
is gone, unannounced) shows as a gap in the publisher's header seq: counted `lost` per key, and logged.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Generic, TypeVar

import msgpack
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common import topics
from common.config import validation_fields
from common.errors import BusError, ConfigError, DecodeError
from common.log import get_logger
from common.messages import Message, parse_encoding, peek_header
from common.seq_gaps import SeqGaps

log = get_logger("bus")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
PASSWORD_ENV = "HYLOC_ZENOH_PASSWORD"  # the password of BusConfig.user, when no password_file is given
MODES = ("peer", "client", "router")
BAD_LOG_PERIOD_S = 10.0  # a flood of bad messages on one key logs once per this, with the count
LOST_LOG_PERIOD_S = 10.0  # messages lost in transit on one key: logged once per this, with the count
# The largest legitimate message is a scan: an HDL-32E revolution (NCLT's lidar) is <= ~70 000 points at 14 bytes
# on the wire, ~1 MB; 8 MiB leaves 8x margin (a 128-beam lidar's 262 144-point scan is 3.7 MB).
DEFAULT_MAX_MESSAGE_BYTES = 8 * 2**20

T = TypeVar("T")
_zenoh_log_started = False


def _start_zenoh_log() -> None:
    """Zenoh's log on, once per process, when $RUST_LOG asks for it (see the module docstring)."""
    global _zenoh_log_started
    if not _zenoh_log_started and os.environ.get("RUST_LOG"):
        zenoh.try_init_log_from_env()
    _zenoh_log_started = True


class BusConfig(BaseModel):
    """How a process joins the bus. Printed by every bus command's --dump-config."""

    # a misspelt key in the `bus` section of --config (e.g. "conect") must not be dropped silently
    model_config = ConfigDict(extra="forbid")
    mode: str = Field("peer", description="peer, client or router")
    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ROUTER])
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_LISTEN])
    bus_config: str | None = Field(None, description="Zenoh JSON5 config file replacing the defaults")
    cfg: list[str] = Field(default_factory=list, description="KEY:VALUE overrides, VALUE in JSON5")
    robot: str = topics.DEFAULT_ROBOT
    max_message_bytes: int = Field(DEFAULT_MAX_MESSAGE_BYTES, gt=0, description=(
        "a typed subscription refuses (counts bad, logs) a larger payload before decoding it"))
    user: str | None = Field(None, description="Zenoh user/password authentication: the user this process logs in "
                             "as (env HYLOC_ZENOH_USER); its password from password_file or $HYLOC_ZENOH_PASSWORD")
    password_file: str | None = Field(None, description="file whose first line is the password of `user` "
                                      "(env HYLOC_ZENOH_PASSWORD_FILE); never a flag value: ps shows those")
    dictionary_file: str | None = Field(None, description="`user:password` lines: every listener of this process "
                                        "then requires one of them (the secured router)")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The bus flags every bus command accepts (DESIGN §8)."""
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("--connect", action="append", metavar="EP",
                   help=f"endpoint to connect to, repeatable (default {DEFAULT_ROUTER}; env HYLOC_CONNECT)")
    g.add_argument("--listen", action="append", metavar="EP",
                   help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN}; env HYLOC_LISTEN)")
    g.add_argument("--mode", choices=MODES, help="Zenoh mode (default peer)")
    g.add_argument("--bus-config", metavar="FILE.json5", help="Zenoh config file (env ZENOH_CONFIG)")
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE", default=None,
                   help="Zenoh config override, e.g. --cfg 'scouting/multicast/enabled:true'")
    g.add_argument("--robot", help=f"robot name, the key prefix hyloc/<robot>/ (default {topics.DEFAULT_ROBOT})")
    g.add_argument("--user", help="authenticate as this Zenoh user (env HYLOC_ZENOH_USER); the password comes from "
                                  "--password-file or $HYLOC_ZENOH_PASSWORD, never from the command line")
    g.add_argument("--password-file", metavar="FILE", help="file holding the password of --user "
                                                         "(env HYLOC_ZENOH_PASSWORD_FILE)")
    g.add_argument("--dictionary-file", metavar="FILE",
                   help="user:password file; every listener of this process then requires authentication (router)")


def _split_env(name: str) -> list[str] | None:
    v = os.environ.get(name)
    return [s.strip() for s in v.split(",") if s.strip()] if v else None


def bus_config_from_args(args: argparse.Namespace, *, mode: str | None = None,
                         listen: list[str] | None = None, connect: list[str] | None = None,
                         file_data: dict[str, Any] | None = None, where: str = "bus flags") -> BusConfig:
    """Flags > env > `file_data` (the `bus` section of --config FILE) > the caller's defaults (e.g. the
    router listens on 7447) > BusConfig defaults."""
    data: dict[str, Any] = {}
    if mode:
        data["mode"] = mode
    if listen is not None:
        data["listen"] = listen
    if connect is not None:
        data["connect"] = connect
    data.update(file_data or {})
    if os.environ.get("ZENOH_CONFIG"):
        data["bus_config"] = os.environ["ZENOH_CONFIG"]
    for env, k in (("HYLOC_CONNECT", "connect"), ("HYLOC_LISTEN", "listen")):
        v = _split_env(env)
        if v is not None:
            for ep in v:
                _check_endpoint(ep, f"${env}")
            data[k] = v
    for env, k in (("HYLOC_ZENOH_USER", "user"), ("HYLOC_ZENOH_PASSWORD_FILE", "password_file")):
        if os.environ.get(env):
            data[k] = os.environ[env]
    for k in ("mode", "connect", "listen", "bus_config", "cfg", "robot", "user", "password_file", "dictionary_file"):
        v = getattr(args, k, None)
        if v is not None:
            data[k] = v
    try:
        bc = BusConfig.model_validate(data)
    except ValidationError as e:  # one line naming each key, as common.config.build_config writes it
        raise ConfigError(f"{where}: invalid BusConfig: {validation_fields(e)}") from e
    if bc.mode not in MODES:
        raise ConfigError(f"--mode: expected one of {list(MODES)}, found {bc.mode!r}")
    for flag, eps in (("--connect", bc.connect), ("--listen", bc.listen)):
        for ep in eps:
            _check_endpoint(ep, flag)
    topics.check_name(bc.robot, "--robot")
    for item in bc.cfg:  # a password in --cfg would show in ps and in --dump-config
        if "password" in item.partition(":")[0].lower():
            raise ConfigError(f"--cfg {item.partition(':')[0]}: expected no password on the command line or in the "
                              "config (ps and --dump-config show them), found one: use --password-file or "
                              f"${PASSWORD_ENV}")
    return bc


def _check_endpoint(ep: str, flag: str) -> None:
    proto, sep, addr = ep.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not addr:
        raise ConfigError(f"{flag}: expected an endpoint like tcp/127.0.0.1:7447, found {ep!r}")


def zenoh_config(bc: BusConfig) -> zenoh.Config:
    """Build the zenoh.Config for `bc` (see the module docstring for precedence)."""
    if bc.bus_config:
        path = Path(bc.bus_config)
        if not path.is_file():
            raise ConfigError(f"{path}: Zenoh config file not found (from --bus-config or ZENOH_CONFIG)")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:
            raise ConfigError(f"{path}: invalid Zenoh config: {e}") from e
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    given = bc.model_fields_set  # with a file, only what flags/env/the caller set overrides it
    try:
        if not bc.bus_config or "mode" in given:
            conf.insert_json5("mode", json.dumps(bc.mode))
        if not bc.bus_config or "connect" in given:
            conf.insert_json5("connect/endpoints", json.dumps(bc.connect))
        if not bc.bus_config or "listen" in given:
            conf.insert_json5("listen/endpoints", json.dumps(bc.listen))
    except Exception as e:
        raise ConfigError(f"bus flags: Zenoh rejected mode/connect/listen: {e}") from e
    for item in bc.cfg:
        k, sep, v = item.partition(":")
        if not sep or not k:
            raise ConfigError(f"--cfg: expected KEY:VALUE, found {item!r}")
        try:
            conf.insert_json5(k, v)
        except Exception as e:
            raise ConfigError(f"--cfg {k}: Zenoh rejected value {v!r}: {e}") from e
    _apply_auth(conf, bc)
    return conf


def _config_value(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def effective_endpoints(conf: zenoh.Config) -> tuple[str, list[str], list[str]]:
    """(mode, connect, listen) as the session will use them: a Zenoh file may set them, per mode or not; a
    listen left to Zenoh ("default") means its own default, every interface."""
    mode = _config_value(conf, "mode") or "peer"
    out = []
    for key in ("connect/endpoints", "listen/endpoints"):
        v = _config_value(conf, key)
        if isinstance(v, dict):  # Zenoh's per-mode form
            v = v.get(mode, [])
        out.append(["default"] if v is None else [str(e) for e in v])
    return mode, out[0], out[1]


def _read_password(bc: BusConfig) -> str | None:
    """The password of `bc.user`: password_file, else $HYLOC_ZENOH_PASSWORD (it never goes through BusConfig, so
    --dump-config cannot print it)."""
    if bc.password_file:
        path = Path(bc.password_file)
        try:
            lines = path.read_text().splitlines()
        except OSError as e:
            raise ConfigError(f"{path}: cannot read the Zenoh password file (password_file): {e}") from e
        if not lines or not lines[0]:
            raise ConfigError(f"{path}: expected the password on the first line (password_file), found nothing")
        return lines[0]
    return os.environ.get(PASSWORD_ENV) or None


def _apply_auth(conf: zenoh.Config, bc: BusConfig) -> None:
    """User/password authentication (Zenoh transport/auth/usrpwd). The user may also come from the Zenoh file.

    A secured process that listens as a peer without a dictionary would let anyone who reaches its port in (peers
    link to each other directly, around the router): refused; secured services run in client mode (no listener,
    config/zenoh/service_secure.json5) or every listener has a dictionary."""
    try:
        if bc.user:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(bc.user))
        if bc.dictionary_file:
            if not Path(bc.dictionary_file).is_file():
                raise ConfigError(f"{bc.dictionary_file}: Zenoh user dictionary not found (dictionary_file)")
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(bc.dictionary_file))
        user = _config_value(conf, "transport/auth/usrpwd/user")
        if bc.password_file and not user:
            raise ConfigError(f"password_file {bc.password_file}: expected a user to go with it (--user, "
                              "$HYLOC_ZENOH_USER or transport/auth/usrpwd/user), found none")
        if user and not _config_value(conf, "transport/auth/usrpwd/password"):
            password = _read_password(bc)
            if password is None:
                raise ConfigError(f"Zenoh user {user!r}: expected a password from --password-file or "
                                  f"${PASSWORD_ENV}, found neither")
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        mode, _, listen = effective_endpoints(conf)
        if user and mode != "client" and listen and not _config_value(conf, "transport/auth/usrpwd/dictionary_file"):
            raise ConfigError(f"Zenoh user {user!r} in {mode} mode listening on {listen} without a "
                              "dictionary_file: other sessions could link to it unauthenticated; expected mode "
                              "client (config/zenoh/service_secure.json5) or a dictionary_file")
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(f"bus authentication settings: Zenoh rejected them: {e}") from e


# ---------------------------------------------------------------- counters
@dataclass
class KeyCounters:
    messages: int = 0
    bytes: int = 0


@dataclass
class ServiceStats:
    """Messages in/out/dropped/bad, per key and in total: the exit summary of every service."""

    inbound: dict[str, KeyCounters] = field(default_factory=lambda: collections.defaultdict(KeyCounters))
    outbound: dict[str, KeyCounters] = field(default_factory=lambda: collections.defaultdict(KeyCounters))
    dropped: int = 0
    bad: int = 0
    #: gaps in the publishers' seq on each key received (common.seq_gaps): messages the bus lost on the way
    seq: SeqGaps = field(default_factory=SeqGaps)
    #: per key, messages with a hyloc encoding whose header did not parse (so not in `seq`'s accounting)
    unnumbered: dict[str, int] = field(default_factory=lambda: collections.defaultdict(int))
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _lost_logged: dict[str, tuple[float, int]] = field(default_factory=dict, repr=False)

    def count_in(self, key: str, nbytes: int, seq: int | None = None, *, unnumbered: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> int:
        """A message received on `key` (`nbytes` on the wire) with its header `seq` (None: not a hyloc message,
        whose seq is not kept; `unnumbered`: one that says it is but whose header does not parse, counted per
        key so that in = numbered + unnumbered and nothing is silent). One lock for all of it: totals() never
        sees a message counted in but not yet in the seq accounting. Returns the messages it shows lost."""
        first = False
        with self._lock:
            c = self.inbound[key]
            c.messages += 1
            c.bytes += nbytes
            if unnumbered:
                self.unnumbered[key] += 1
                first = self.unnumbered[key] == 1
        if unnumbered and first:  # the typed decoder (if any) logs each bad one: here once per key is enough
            log.warning("%s: a message with a hyloc encoding but no readable header (counted `unnumbered`): its "
                        "seq cannot show what the bus lost around it", key)
        return 0 if seq is None else self.count_seq(key, seq, clock)

    def count_out(self, key: str, nbytes: int) -> None:
        with self._lock:
            c = self.outbound[key]
            c.messages += 1
            c.bytes += nbytes

    def count_seq(self, key: str, seq: int, clock: Callable[[], float] = time.monotonic) -> int:
        """The header seq of a message received on `key`: a forward gap counts its messages lost, logged once
        per key every LOST_LOG_PERIOD_S with the count since. Returns the number this message shows lost."""
        with self._lock:
            gap = self.seq.add(key, seq)
            if not gap:
                return 0
            lost = self.seq.keys[key].lost
            now = clock()
            last = self._lost_logged.get(key)
            if last is not None and now - last[0] < LOST_LOG_PERIOD_S:
                return gap
            self._lost_logged[key] = (now, lost)
        since = lost - (last[1] if last else 0)
        log.warning("%s: %d messages lost on the way (a gap in the publisher's seq before %d; %d on this key in all): "
                    "a Zenoh transport closed under load drops what it held (RUST_LOG=warn shows Zenoh's log), or a "
                    "replayed recording lacks them", key, since, seq, lost)
        return gap

    def count_dropped(self, n: int = 1) -> None:
        with self._lock:
            self.dropped += n

    def count_bad(self, n: int = 1) -> None:
        with self._lock:
            self.bad += n

    def totals(self) -> dict[str, int]:
        with self._lock:
            return {"in": sum(c.messages for c in self.inbound.values()),
                    "out": sum(c.messages for c in self.outbound.values()),
                    "dropped": self.dropped, "bad": self.bad, "lost": self.seq.lost(),
                    "unnumbered": sum(self.unnumbered.values())}

    def received(self) -> dict[str, int]:
        """Messages in per key (the `in` total split by key: which stream a loss or a flood is on)."""
        with self._lock:
            return {k: c.messages for k, c in sorted(self.inbound.items())}

    def lost_by_key(self) -> dict[str, int]:
        with self._lock:
            return {k: q.lost for k, q in sorted(self.seq.keys.items()) if q.lost}

    def unnumbered_by_key(self) -> dict[str, int]:
        with self._lock:
            return {k: n for k, n in sorted(self.unnumbered.items()) if n}

    def summary(self, service: str) -> str:
        t = self.totals()
        unnumbered = f", unnumbered {t['unnumbered']}" if t["unnumbered"] else ""
        return (f"{service}: done: messages in {t['in']}, out {t['out']}, dropped {t['dropped']}, bad {t['bad']}, "
                f"lost {t['lost']}{unnumbered}")


# ---------------------------------------------------------------- publish / subscribe
class Publisher:
    """Publishes messages on one key with a per-publisher `seq` counter and the schema's encoding.

    block=True uses congestion control BLOCK (scans and BEV images: large messages are otherwise
    dropped under load).
    """

    def __init__(self, session: zenoh.Session, key: str, stats: ServiceStats, *, block: bool,
                 encoding: str | None = None) -> None:
        self.key = key
        self._stats = stats
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        kwargs: dict[str, Any] = {"congestion_control": cc}
        if encoding:
            kwargs["encoding"] = zenoh.Encoding(encoding)
        self._pub = session.declare_publisher(key, **kwargs)
        self._encodings: dict[str, zenoh.Encoding] = {}
        self.seq = 0

    def publish(self, msg: Message) -> int:
        """Encode `msg` with this publisher's next seq (the message's own seq is ignored) and put it.
        Returns the seq it was sent with."""
        wire = msg.to_wire()
        wire["seq"] = seq = self.seq
        payload = msgpack.packb(wire, use_bin_type=True)
        enc = self._encodings.get(msg.SCHEMA)
        if enc is None:  # one Encoding object per schema, not one per message
            enc = self._encodings[msg.SCHEMA] = zenoh.Encoding(msg.encoding())
        self._pub.put(payload, encoding=enc)
        self.seq += 1
        self._stats.count_out(self.key, len(payload))
        return seq

    def put_raw(self, payload: bytes, encoding: str | None = None) -> None:
        """Put bytes as they are (replay: byte-identical payloads)."""
        if encoding:
            self._pub.put(payload, encoding=zenoh.Encoding(encoding))
        else:
            self._pub.put(payload)
        self._stats.count_out(self.key, len(payload))

    def undeclare(self) -> None:
        self._pub.undeclare()


@dataclass(frozen=True)
class Received:
    """One sample as it came off the bus: key, payload bytes, encoding string, receive time (ns)."""

    key: str
    payload: bytes
    encoding: str
    recv_ns: int


class Subscription:
    """A bounded queue fed from the Zenoh callback thread; never blocks that thread.

    capacity bounds the number of queued samples and max_bytes their total size; a sample that
    does not fit is dropped and counted in `dropped` (and in the service's stats). capacity 0 keeps
    no queue: only `on_sample` (which must be quick) sees the samples.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, stats: ServiceStats, *,
                 capacity: int = 1024, max_bytes: int = 512 * 2**20,
                 on_sample: Callable[[Received], None] | None = None) -> None:
        self.key_expr = key_expr
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.dropped = 0
        self._stats = stats
        self._queue: collections.deque[Received] = collections.deque()
        self._bytes = 0
        self._peak = (0, 0)  # the most messages and bytes ever queued at once: a backlog the reader fell into
        self._cond = threading.Condition()
        self._on_sample = on_sample
        self._sub: Any = session.declare_subscriber(key_expr, self._callback)

    def _callback(self, sample: zenoh.Sample) -> None:
        self.offer(Received(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns()))

    def offer(self, rec: Received) -> None:
        """What the Zenoh callback does with a sample (tests hand samples in here without a network)."""
        payload = rec.payload
        seq, unnumbered = None, False
        if parse_encoding(rec.encoding) is not None:  # a hyloc message: its seq shows what the bus lost
            try:
                seq = peek_header(payload)["seq"]
            except DecodeError:  # counted here; the typed decoder (or the consumer) also counts it bad
                unnumbered = True
        self._stats.count_in(rec.key, len(payload), seq, unnumbered=unnumbered)
        if self._on_sample is not None:
            try:
                self._on_sample(rec)
            except Exception:  # a handler bug must not kill Zenoh's thread: log it, count it, go on
                self._stats.count_bad()
                log.exception("%s: handler failed on a sample of %s", self.key_expr, rec.key)
        if self.capacity == 0:
            return
        with self._cond:
            if len(self._queue) >= self.capacity or self._bytes + len(payload) > self.max_bytes:
                self.dropped += 1
                self._stats.count_dropped()
                return
            self._queue.append(rec)
            self._bytes += len(payload)
            self._peak = (max(self._peak[0], len(self._queue)), max(self._peak[1], self._bytes))
            self._cond.notify()

    def get(self, timeout: float | None = None) -> Received | None:
        """The oldest queued sample, waiting up to `timeout` s (None: forever); None if none came."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: bool(self._queue), timeout):
                return None
            rec = self._queue.popleft()
            self._bytes -= len(rec.payload)
            return rec

    def drain(self) -> list[Received]:
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            self._bytes = 0
            return out

    def __len__(self) -> int:
        return len(self._queue)

    def backlog(self) -> dict[str, int]:
        """What waits in the queue now and the most it ever held (messages, bytes), with its bounds."""
        with self._cond:
            return {"messages": len(self._queue), "bytes": self._bytes, "peak_messages": self._peak[0],
                    "peak_bytes": self._peak[1], "capacity": self.capacity, "max_bytes": self.max_bytes}

    def undeclare(self) -> None:
        """Stop receiving (idempotent); what is queued stays readable with get()/drain()."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class TypedDecoder(Generic[T]):
    """Decodes payloads with `decode` (e.g. `Odometry.decode`); a DecodeError is counted in the service's
    `bad` counter and logged, once per key and at most every `period_s` (with how many were not logged),
    and gives None: a node logs a bad message, counts it, and goes on (DESIGN §4). A payload over
    `max_bytes` (None: no limit) is refused the same way before it is decoded, so a flood of huge
    messages costs no decoding."""

    def __init__(self, decode: Callable[[bytes], T], stats: ServiceStats, *, period_s: float = BAD_LOG_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic, max_bytes: int | None = None) -> None:
        self._decode = decode
        self.max_bytes = max_bytes
        self._stats = stats
        self._period_s = period_s
        self._clock = clock
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = collections.defaultdict(int)
        self._lock = threading.Lock()

    def __call__(self, rec: Received) -> T | None:
        if self.max_bytes is not None and len(rec.payload) > self.max_bytes:
            self._stats.count_bad()
            self._log(rec.key, DecodeError(f"oversize: {len(rec.payload)} bytes > limit {self.max_bytes} bytes "
                                           "(bus max_message_bytes), not decoded"))
            return None
        try:
            return self._decode(rec.payload)
        except DecodeError as e:
            self._stats.count_bad()
            self._log(rec.key, e)
            return None

    def _log(self, key: str, e: DecodeError) -> None:
        now = self._clock()
        with self._lock:  # callbacks of several keys may run on several Zenoh threads
            last = self._last_log.get(key)
            if last is not None and now - last < self._period_s:
                self._unlogged[key] += 1
                return
            self._last_log[key] = now
            more = self._unlogged.pop(key, 0)
        log.warning("%s: dropped a bad message: %s%s", key, e,
                    f" ({more} more bad on this key not logged since)" if more else "")


class TypedSubscription(Generic[T]):
    """A subscription that hands on decoded messages (see `Bus.subscribe_typed`).

    With a handler (capacity 0) every good message goes to `handler(msg, rec)` on the Zenoh thread (keep
    it quick). Queued (capacity > 0, no handler), `get()` decodes off the Zenoh thread — a 1 MB scan is
    not decoded where it would hold up the session.
    """

    def __init__(self, sub: Subscription, decode: TypedDecoder[T]) -> None:
        self.sub = sub
        self.decode = decode

    @property
    def dropped(self) -> int:
        return self.sub.dropped

    def offer(self, rec: Received) -> None:
        self.sub.offer(rec)

    def get(self, timeout: float | None = None) -> tuple[T, Received] | None:
        """The oldest good queued message and its sample, waiting up to `timeout` s (None: forever) in
        all; bad ones on the way are counted and skipped. None if no good one came in time."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            rec = self.sub.get(left)
            if rec is None:
                return None
            msg = self.decode(rec)
            if msg is not None:
                return msg, rec

    def __len__(self) -> int:
        return len(self.sub)

    def undeclare(self) -> None:
        self.sub.undeclare()


def _decoder_of(schema: Any) -> Callable[[bytes], Any]:
    """A Message class decodes with its `decode`; any other callable is a decoder itself."""
    decode = getattr(schema, "decode", None)
    return decode if callable(decode) else schema


# ---------------------------------------------------------------- the session
class Bus:
    """One process's membership of the bus: the Zenoh session, its liveliness token, signal handling.

    Use as a context manager; SIGINT/SIGTERM set `stop` (a threading.Event) so the main loop ends
    and `close()` runs. A second signal raises KeyboardInterrupt. Always closes the session:
    an open one hangs interpreter exit.
    """

    def __init__(self, service: str, config: BusConfig, *, token: bool = True,
                 handle_signals: bool = True) -> None:
        self.service = topics.check_name(service, "service")
        self.config = config
        self.robot = config.robot
        self.stats = ServiceStats()
        self.stop = threading.Event()
        self._closables: list[Any] = []
        self._old_handlers: dict[int, Any] = {}
        self._conf = zenoh_config(config)
        _start_zenoh_log()
        try:
            self.session = zenoh.open(self._conf)
        except ConfigError:
            raise
        except Exception as e:
            raise BusError(f"{service}: cannot open a Zenoh session (mode {config.mode}, connect "
                           f"{config.connect}, listen {config.listen}): {e}") from e
        self._token = self.session.liveliness().declare_token(topics.alive_key(service, self.robot)) \
            if token else None
        self.started_ns = time.time_ns()
        self._publishes: list[str] = []
        self._subscribes: list[str] = []
        self._queues: list[Subscription] = []  # the subscriptions that queue (capacity > 0): their backlog in info
        # `hyloc status` asks every service what it publishes and subscribes, with its counters
        self._info = self.session.declare_queryable(topics.info_key(service, self.robot), self._on_info) \
            if token else None
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        self._closed = False

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.stop.is_set():
            raise KeyboardInterrupt
        log.info("%s: %s received, stopping", self.service, signal.Signals(signum).name)
        self.stop.set()

    def info(self) -> dict[str, Any]:
        """This service's self-description, as `hyloc status` shows it."""
        return {"service": self.service, "robot": self.robot, "pid": os.getpid(), "started_ns": self.started_ns,
                "zid": str(self.session.info.zid()), "publishes": sorted(set(self._publishes)),
                "subscribes": sorted(set(self._subscribes)), "counters": self.stats.totals(),
                "received": self.stats.received(), "lost": self.stats.lost_by_key(),
                "unnumbered": self.stats.unnumbered_by_key(),
                "queued": self._backlogs()}

    def _backlogs(self) -> dict[str, dict[str, int]]:
        """Each queue's backlog by its key expression (a second queue on the same one as `<expr>#2`, ...)."""
        out: dict[str, dict[str, int]] = {}
        for q in self._queues:
            name, n = q.key_expr, 1
            while name in out:
                n += 1
                name = f"{q.key_expr}#{n}"
            out[name] = q.backlog()
        return out

    def _on_info(self, query: zenoh.Query) -> None:
        # reply on the concrete key: replies on the query's wildcard would be consolidated into one
        query.reply(topics.info_key(self.service, self.robot), msgpack.packb(self.info(), use_bin_type=True))

    def key(self, suffix: str) -> str:
        return topics.key(suffix, self.robot)

    def publisher(self, key: str, *, block: bool = False, encoding: str | None = None) -> Publisher:
        pub = Publisher(self.session, key, self.stats, block=block, encoding=encoding)
        self._closables.append(pub)
        self._publishes.append(key)
        return pub

    def subscribe(self, key_expr: str, **kwargs: Any) -> Subscription:
        sub = Subscription(self.session, key_expr, self.stats, **kwargs)
        self._closables.append(sub)
        self._subscribes.append(key_expr)
        if sub.capacity > 0:
            self._queues.append(sub)
        return sub

    def subscribe_typed(self, key_expr: str, schema: type[T] | Callable[[bytes], T],
                        handler: Callable[[T, Received], None] | None = None, *, capacity: int | None = None,
                        **kwargs: Any) -> TypedSubscription[T]:
        """Subscribe and decode every payload as `schema` (a Message class, or a `bytes -> T` decoder).

        With `handler`: called as handler(msg, rec) for every good message on the Zenoh thread (capacity
        defaults to 0: no queue). Without: messages queue (capacity default 1024) for `get()`. Either way
        a payload that does not decode, or is over the bus config's max_message_bytes, is counted in
        `stats.bad`, logged rate-limited per key, and skipped.
        """
        decoder: TypedDecoder[T] = TypedDecoder(_decoder_of(schema), self.stats,
                                                max_bytes=self.config.max_message_bytes)
        if handler is None:
            sub = self.subscribe(key_expr, capacity=1024 if capacity is None else capacity, **kwargs)
            return TypedSubscription(sub, decoder)
        if capacity:
            raise ValueError(f"{key_expr}: subscribe_typed takes a handler or a queue (capacity), not both")

        def on_sample(rec: Received) -> None:
            msg = decoder(rec)
            if msg is not None:
                handler(msg, rec)

        return TypedSubscription(self.subscribe(key_expr, capacity=0, on_sample=on_sample, **kwargs), decoder)

    def queryable(self, key_expr: str, handler: Callable[[zenoh.Query], None]) -> Any:
        q = self.session.declare_queryable(key_expr, handler)
        self._closables.append(q)
        return q

    def service_infos(self, timeout: float = 1.0) -> list[dict[str, Any]]:
        """The self-descriptions of every service on the bus (see `info`)."""
        out = []
        for reply in self.session.get(topics.INFO_ALL, timeout=timeout):
            if reply.ok is not None:
                try:
                    out.append(msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False))
                except (msgpack.ExtraData, msgpack.FormatError, ValueError):
                    self.stats.count_bad()
        return sorted(out, key=lambda d: (str(d.get("robot")), str(d.get("service")), int(d.get("pid", 0))))

    def alive_services(self, timeout: float = 1.0) -> list[tuple[str, str]]:
        """(robot, service) of every liveliness token on the bus now."""
        out = []
        for reply in self.session.liveliness().get(topics.ALIVE_ALL, timeout=timeout):
            if reply.ok is not None:
                parsed = topics.parse_alive_key(str(reply.ok.key_expr))
                if parsed:
                    out.append(parsed)
        return sorted(set(out))

    def endpoints(self) -> str:
        """A short description of how this session is attached (for start-up status lines)."""
        mode, connect, listen = effective_endpoints(self._conf)  # a Zenoh file may have set them
        user = _config_value(self._conf, "transport/auth/usrpwd/user")
        return (f"zid {self.session.info.zid()} mode {mode} connect {','.join(connect) or '-'} "
                f"listen {','.join(listen) or '-'}" + (f" user {user}" if user else ""))

    def wait(self, timeout: float) -> bool:
        """Sleep up to `timeout` s; True when asked to stop."""
        return self.stop.wait(timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for c in reversed(self._closables):
            try:
                c.undeclare()
            except Exception as e:  # the session may already be half-down at exit
                log.debug("undeclare failed: %s", e)
        if self._info is not None:
            try:
                self._info.undeclare()
            except Exception as e:
                log.debug("info undeclare failed: %s", e)
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception as e:
                log.debug("token undeclare failed: %s", e)
        self.session.close()
        for sig, h in self._old_handlers.items():
            signal.signal(sig, h)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_subscribers(bus: Bus, key: str, timeout: float) -> bool:
    """Wait until someone subscribes to `key` (publisher matching status). True if matched."""
    probe = bus.session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status: Any = probe.matching_status  # a MatchingStatus at runtime (the stub says bool)
            if getattr(status, "matching", status):
                return True
            if bus.wait(0.05):
                return False
        return False
    finally:
        probe.undeclare()


def iter_until_stopped(bus: Bus, items: Iterable[Any]) -> Iterable[Any]:
    for it in items:
        if bus.stop.is_set():
            return
        yield it
