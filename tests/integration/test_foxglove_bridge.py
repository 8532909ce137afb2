"""`hyloc foxglove` as a real process on a loopback bus: a WebSocket client speaking the Foxglove protocol gets the
server info and every channel advertised with its foxglove schema, subscribes, and receives a ground truth
published on the bus and the NDT map, both decoded with the advertised protobuf schemas; a garbage payload on the
bus is counted and logged while the bridge goes on.

foxglove-sdk 0.30's server speaks `foxglove.sdk.v1`, the successor of `foxglove.websocket.v1` (same operations:
serverInfo, advertise, subscribe, binary message data); the client offers both, as the Foxglove app does."""

from __future__ import annotations

import asyncio
import base64
import json
import signal
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets

from common import topics
from common.bus import Bus, BusConfig, wait_for_subscribers
from common.foxglove_channels import FoxgloveConverter
from common.geometry import Pose
from common.messages import PoseStamped
from services.export.foxglove_read import message_class
from tests.support.procs import free_port, hyloc, router

pytestmark = pytest.mark.integration
MAP = Path(__file__).resolve().parents[2] / "recordings" / "regression" / "tiny_map.npz"
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
T0 = 1_326_030_975_000_000_000
MESSAGE_DATA = 0x01  # binary opcode of a message on a subscription


def protobuf_class(channel: dict[str, Any]) -> Any:
    """The protobuf class of an advertised channel, from the schema the server sent (base64 FileDescriptorSet)."""
    return message_class(channel["schemaName"], base64.b64decode(channel["schema"]))


async def session(ws_port: int, publish: Any) -> tuple[str | None, dict[str, Any], dict[str, dict[str, Any]],
                                                       dict[str, Any]]:
    """Connect, collect serverInfo and advertisements, subscribe to ground truth and the map, publish ground truth
    on the bus until both arrived. Returns (subprotocol, serverInfo, channels by topic, decoded by topic)."""
    want = set(FoxgloveConverter().channels())
    gt_topic = "/" + topics.key(topics.GROUND_TRUTH)
    async with websockets.connect(f"ws://127.0.0.1:{ws_port}", subprotocols=SUBPROTOCOLS,  # type: ignore[arg-type]
                                  max_size=None) as ws:
        info: dict[str, Any] = {}
        channels: dict[str, dict[str, Any]] = {}
        deadline = time.monotonic() + 20
        while not (info and want <= set(channels)) and time.monotonic() < deadline:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "serverInfo":
                info = msg
            elif msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        subs = {1: gt_topic, 2: "/hyloc/map"}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))
        decoded: dict[str, Any] = {}
        while len(decoded) < len(subs) and time.monotonic() < deadline + 20:
            publish()
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.3)
            except TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                topic = subs[sub_id]
                decoded[topic] = protobuf_class(channels[topic]).FromString(frame[13:])
        return ws.subprotocol, info, channels, decoded


def test_bridge_advertises_and_serves_foxglove_channels(tmp_path: Path) -> None:
    port, ws_port = free_port(), free_port()
    cfg = tmp_path / "bridge.json"
    cfg.write_text(json.dumps({"map_period_s": 0.5, "view": {"map_max_cells": 300}}))
    r = router(port)
    bridge = None
    try:
        bridge = hyloc("foxglove", "--port", str(ws_port), "--map", str(MAP), "--config", str(cfg), port=port)
        line = bridge.wait_for("foxglove: serving", timeout=60)
        assert f"ws://127.0.0.1:{ws_port}" in line
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        gt = PoseStamped(stamp_ns=T0, T_map_base=Pose(np.array([12.5, -3.25, 1.0]), np.array([0.0, 0.0, 0.6, 0.8])))
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            pub = bus.publisher(bus.key(topics.GROUND_TRUTH))
            assert wait_for_subscribers(bus, pub.key, 20)
            pub.put_raw(b"\x93garbage", "application/msgpack;PoseStamped/1")  # counted, logged, and the bridge goes on
            proto, info, channels, decoded = asyncio.run(session(ws_port, lambda: pub.publish(gt)))
        assert bridge.stop(signal.SIGINT) == 0, bridge.output()[-3000:]
    finally:
        if bridge is not None:
            bridge.kill()
        r.stop()

    assert proto in SUBPROTOCOLS
    assert info["name"] == "hyloc"
    types = FoxgloveConverter().channels()
    assert {t: (c["schemaName"], c["encoding"], c["schemaEncoding"]) for t, c in channels.items()} == {
        t: (f"foxglove.{cls.__name__}", "protobuf", "protobuf") for t, cls in types.items()}
    pif = decoded["/" + topics.key(topics.GROUND_TRUTH)]
    assert pif.frame_id == "map" and (pif.timestamp.seconds, pif.timestamp.nanos) == (T0 // 10**9, T0 % 10**9)
    assert (pif.pose.position.x, pif.pose.position.y, pif.pose.orientation.w) == (12.5, -3.25, 0.8)
    scene = decoded["/hyloc/map"]
    assert scene.entities[0].id == "ndt_map" and len(scene.entities[0].cubes) == 300
    out = bridge.output()
    # the garbage has a hyloc encoding but no header: bad (refused) and unnumbered (no seq to count gaps by)
    assert "bad 1, lost 0, unnumbered 1;" in out and "failed to decode 1," in out \
        and "ground_truth: failed to decode" in out, out[-2000:]
