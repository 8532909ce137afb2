"""Recorder node: subscribe to `hyloc/**` (or the given keys) and record bytes as received."""

from __future__ import annotations

import json
import time

from common.bus import Bus, BusConfig
from common.log import get_logger
from common.recording import RecordingWriter
from services.recorder.config import RecorderConfig
from services.recorder.core import RecorderCore

log = get_logger("record")


def run_recorder(cfg: RecorderConfig, bus_cfg: BusConfig) -> int:
    """Record until SIGINT/SIGTERM (or `cfg.duration_s`). Returns the exit code."""
    writer = RecordingWriter(cfg.output, chunk_size=cfg.chunk_size_bytes,
                             metadata={"keys": json.dumps(cfg.keys), "config": cfg.model_dump_json(),
                                       "started_ns": str(time.time_ns())})
    core = RecorderCore(writer, flush_interval_ns=int(cfg.flush_interval_s * 1e9))
    with Bus("recorder", bus_cfg) as bus:
        subs = [bus.subscribe(k, capacity=cfg.queue_messages, max_bytes=cfg.queue_bytes) for k in cfg.keys]
        print(f"recorder: recording {', '.join(cfg.keys)} -> {cfg.output} ({bus.endpoints()})", flush=True)
        deadline = time.monotonic() + cfg.duration_s if cfg.duration_s else None
        try:
            while not bus.stop.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                got = False
                for sub in subs:
                    rec = sub.get(timeout=0.05 if len(subs) == 1 else 0.0)
                    if rec is not None:
                        core.on_sample(rec)
                        got = True
                        # drain what is queued without waiting, up to a bound so flushes stay timely
                        for _ in range(256):
                            more = sub.get(timeout=0)
                            if more is None:
                                break
                            core.on_sample(more)
                if not got and len(subs) > 1:
                    time.sleep(0.01)
                core.tick(time.time_ns())
        finally:
            # Unsubscribe first so nothing arrives after the drain, then write what is queued.
            for sub in subs:
                sub.undeclare()
            for sub in subs:
                for rec in sub.drain():
                    core.on_sample(rec)
            dropped = sum(s.dropped for s in subs)
            writer.add_metadata("hyloc.recorder.stats", {
                "recorded": str(core.counts.recorded), "bytes": str(core.counts.bytes),
                "dropped": str(dropped), "foreign": str(writer.stats.foreign),
                "bad_header": str(writer.stats.bad_header)})
            core.finish()
            t = bus.stats.totals()
            print(f"recorder: done: messages in {t['in']}, recorded {core.counts.recorded}, "
                  f"dropped {dropped}, bad {writer.stats.bad_header}, foreign {writer.stats.foreign} "
                  f"-> {cfg.output}", flush=True)
    return 0
