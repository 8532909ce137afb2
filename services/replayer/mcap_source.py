"""MCAP source of the replayer: recorded messages, byte-identical, paced by their log time."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from common import topics
from common.recording import read_recording, recording_summary
from common.topics import key_matches
from services.replayer.core import ReplayItem, ReplayTimingConfig


class McapSource:
    """Re-opens the recording on every pass (replay --loop); reads lazily, in log-time order."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.summary = recording_summary(self.path)  # RecordingError on unfinished/corrupt files
        self.total = int(self.summary["message_count"])
        self.keys = sorted(self.summary["per_topic"])
        self.kind = "mcap"
        self.label = str(self.path)
        # a recording that holds its own replay/status replays it; a second one would contradict it
        self.publishes_status = not any(k.endswith("/" + topics.REPLAY_STATUS) for k in self.keys)

    def replayed_keys(self, cfg: ReplayTimingConfig) -> list[str]:
        return [k for k in self.keys if cfg.topics is None or any(key_matches(e, k) for e in cfg.topics)]

    def count_in_window(self, cfg: ReplayTimingConfig) -> int:
        """Messages on the replayed keys (the --start/--end window is not applied: an upper bound)."""
        return sum(int(self.summary["per_topic"][k]) for k in self.replayed_keys(cfg))

    def wait_key(self, cfg: ReplayTimingConfig) -> str | None:
        """A key the replay will actually publish (a subscriber of it means someone listens)."""
        keys = self.replayed_keys(cfg)
        return keys[0] if keys else None

    def describe(self) -> str:
        return f"{self.path} ({self.total} messages, {len(self.keys)} keys)"

    def __call__(self) -> Iterator[ReplayItem]:
        for m in read_recording(self.path):
            yield ReplayItem(t_ns=m.log_time_ns, key=m.key, payload=m.payload, encoding=m.encoding,
                             is_scan=m.key.endswith("/" + topics.LIDAR_POINTS))
