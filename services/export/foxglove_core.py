"""The Foxglove exporter's pure core: recorded hyloc messages in, Foxglove items out (no files: the caller
reads the recording and writes the MCAP)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from common.foxglove_channels import FoxgloveConverter, FoxgloveItem
from common.ndt_map import NdtMap
from common.recording import RecordedMessage


def export_items(records: Iterable[RecordedMessage], converter: FoxgloveConverter,
                 ndt_map: NdtMap | None = None) -> Iterator[FoxgloveItem]:
    """Every recorded message of the converter's robot as Foxglove items, in recording order. The NDT map, when
    given, comes first, logged at the first converted message's stamp (so it is there from the start of
    playback). Poses still waiting for their odometry at the end are counted unpaired. Undecodable payloads are
    counted in `converter.stats` and skipped, never fatal."""
    map_pending = ndt_map is not None
    for rec in records:
        items = converter.convert_payload(rec.key, rec.payload, rec.encoding)
        if items and map_pending and ndt_map is not None:
            map_pending = False
            yield converter.map_scene(ndt_map, min(it.log_time_ns for it in items))
        yield from items
    converter.finish()
