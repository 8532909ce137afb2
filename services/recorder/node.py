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
        deadline = time.time_ns() + int(cfg.duration_s * 1e9) if cfg.duration_s else None
        try:
            core.run(subs, stop=bus.stop.is_set, clock_ns=time.time_ns, deadline_ns=deadline)
        finally:
            c = core.counts
            try:
                writer.add_metadata("hyloc.recorder.stats", {
                    "recorded": str(c.recorded), "bytes": str(c.bytes), "dropped": str(c.dropped),
                    "foreign": str(writer.stats.foreign), "bad_header": str(writer.stats.bad_header),
                    # messages the bus lost before they reached the recorder (seq gaps per key): not in the file
                    "lost": str(bus.stats.totals()["lost"]), "lost_by_key": json.dumps(bus.stats.lost_by_key())})
            finally:
                core.finish()
            t = bus.stats.totals()
            print(f"recorder: done: messages in {t['in']}, recorded {c.recorded}, "
                  f"dropped {c.dropped}, bad {writer.stats.bad_header}, foreign {writer.stats.foreign}, "
                  f"lost {t['lost']} "
                  f"-> {cfg.output}", flush=True)
    return 0
