"""The bridge's pure core: bus samples in, Foxglove items out, and when to re-send the map (the caller passes
the time; this never reads a clock)."""

from __future__ import annotations

from common.foxglove_channels import FoxgloveConverter, FoxgloveItem
from common.ndt_map import NdtMap


class BridgeCore:
    """Converts every sample of the converter's robot (failed decodes counted in `converter.stats`, never fatal)
    and re-sends the NDT map every `map_period_ns` of the caller's clock, logged at the newest sensor stamp seen
    (so it sits on the data's timeline)."""

    def __init__(self, converter: FoxgloveConverter, ndt_map: NdtMap | None = None,
                 map_period_ns: int = 5_000_000_000) -> None:
        self.converter = converter
        self.ndt_map = ndt_map
        self.map_period_ns = map_period_ns
        self.latest_stamp_ns = 0
        self._map_sent_ns: int | None = None
        self.map_sent = 0

    def on_sample(self, key: str, payload: bytes, encoding: str) -> list[FoxgloveItem]:
        items = self.converter.convert_payload(key, payload, encoding)
        if items:
            self.latest_stamp_ns = max(self.latest_stamp_ns, max(it.log_time_ns for it in items))
        return items

    def due(self, now_ns: int) -> list[FoxgloveItem]:
        """The map, when it is time to (re-)send it; else nothing."""
        if self.ndt_map is None or (self._map_sent_ns is not None and now_ns - self._map_sent_ns < self.map_period_ns):
            return []
        self._map_sent_ns = now_ns
        self.map_sent += 1
        return [self.converter.map_scene(self.ndt_map, self.latest_stamp_ns)]
