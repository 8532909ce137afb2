"""`hyloc foxglove`: the live Foxglove bridge (bus -> foxglove-sdk WebSocket server on 127.0.0.1)."""
