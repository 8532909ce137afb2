"""MCAP source of the replayer: recorded messages, byte-identical, paced by their log time."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from common import topics
from common.recording import read_recording, recording_summary
from services.replayer.core import ReplayItem


class McapSource:
    """Re-opens the recording on every pass (replay --loop); reads lazily, in log-time order."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.summary = recording_summary(self.path)  # RecordingError on unfinished/corrupt files
        self.total = int(self.summary["message_count"])
        self.keys = sorted(self.summary["per_topic"])

    def __call__(self) -> Iterator[ReplayItem]:
        for m in read_recording(self.path):
            yield ReplayItem(t_ns=m.log_time_ns, key=m.key, payload=m.payload, encoding=m.encoding,
                             is_scan=m.key.endswith("/" + topics.LIDAR_POINTS))
