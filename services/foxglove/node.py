"""Bridge node: subscribe hyloc/<robot>/** on the bus, convert, and log to foxglove-sdk channels whose sink is
its WebSocket server (the Foxglove app connects to ws://HOST:PORT)."""

from __future__ import annotations

import time
from typing import Any

from common import topics
from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.foxglove_channels import ChannelSet, FoxgloveConverter
from common.log import get_logger
from common.ndt_map import NdtMap
from services.foxglove.config import FoxgloveBridgeConfig
from services.foxglove.core import BridgeCore

log = get_logger("foxglove")


def start_server(cfg: FoxgloveBridgeConfig, ctx: Any) -> Any:
    """foxglove-sdk's WebSocket server of context `ctx` on cfg.host:cfg.port; ConfigError naming the address when
    it cannot listen there (a taken port, an address not of this machine)."""
    import foxglove  # the Rust extension only for this command

    try:
        return foxglove.start_server(name="hyloc", host=cfg.host, port=cfg.port, context=ctx)
    except RuntimeError as e:  # the SDK's FoxgloveError
        raise ConfigError(f"foxglove: cannot serve ws://{cfg.host}:{cfg.port} (host, port): {e}") from e


def run_bridge(cfg: FoxgloveBridgeConfig, bus_cfg: BusConfig) -> int:
    """Serve until SIGINT/SIGTERM. Returns the exit code."""
    import foxglove

    ndt_map = NdtMap.load(cfg.map) if cfg.map else None
    converter = FoxgloveConverter(cfg.view, bus_cfg.robot)
    core = BridgeCore(converter, ndt_map, int(cfg.map_period_s * 1e9))
    ctx = foxglove.Context()
    channels = ChannelSet(ctx, converter.channels())
    channels.declare()  # every channel advertised from the start, before the first message
    with Bus("foxglove", bus_cfg) as bus:
        server = start_server(cfg, ctx)  # a HylocError here closes the bus on the way out
        try:
            sub = bus.subscribe(f"{topics.prefix(bus.robot)}/**", capacity=cfg.queue_messages)
            print(f"foxglove: serving ws://{cfg.host}:{server.port} (open it in the Foxglove app), "
                  f"bridging {topics.prefix(bus.robot)}/** ({bus.endpoints()})", flush=True)
            while not bus.stop.is_set():
                channels.log(core.due(time.monotonic_ns()))
                rec = sub.get(timeout=0.2)
                if rec is not None:
                    bad = converter.stats.bad
                    channels.log(core.on_sample(rec.key, rec.payload, rec.encoding))
                    if converter.stats.bad > bad:  # counted where `hyloc status` reads a service's counters
                        bus.stats.count_bad()
                        if converter.stats.bad_per_key[rec.key] == 1:  # the first per key; the summary counts all
                            log.warning("%s: failed to decode: %s", rec.key, converter.stats.first_error[rec.key])
        finally:
            server.stop()
            channels.close()
            st = converter.stats
            print(f"{bus.stats.summary('foxglove')}; converted {st.converted} -> {st.items} Foxglove messages, "
                  f"failed to decode {st.bad}, map sent {core.map_sent} times", flush=True)
    return 0
