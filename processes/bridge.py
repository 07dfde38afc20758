"""bridge: the Foxglove live view. A Foxglove WebSocket server (foxglove-sdk) that sends
every topic of the rig as it happens, in the same Foxglove schemas the logger writes
(schemas/recorded.py), so Foxglove connected to `ws://HOST:PORT` shows the rig live with
the shipped layout.

A topic nobody in Foxglove subscribed to costs only its decoding: its conversion (a camera
frame's costs most) is skipped.
"""

from __future__ import annotations

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.processes.configs.bridge import BridgeConfig
from teledemo.schemas import recorded
from teledemo.schemas.codec import Message

CONFIG_CLASS = BridgeConfig


class FoxgloveBridge:
    """Forwards bus messages to Foxglove's live server, in the logger's Foxglove schemas."""

    def __init__(self, host: str, port: int, name: str):
        import foxglove

        self._foxglove = foxglove
        self.server = foxglove.start_server(name=name, host=host, port=port)
        self.channels: dict[str, object] = {}
        self.by_topic: dict[str, list] = {}  # bus topic -> its Foxglove channels

    def forward(self, topic: str, recv_ns: int, msg: Message) -> None:
        known = self.by_topic.get(topic)
        if known and not any(ch.has_sinks() for ch in known):
            return  # nobody subscribed: skip the conversion
        out = self.by_topic.setdefault(topic, [])
        for rec in recorded.records(topic, msg):
            channel = self.channels.get(rec.topic)
            if channel is None:
                channel = self._foxglove.Channel(
                    rec.topic, schema=rec.schema, message_encoding=rec.message_encoding
                )
                self.channels[rec.topic] = channel
            if channel not in out:
                out.append(channel)
            channel.log(rec.data, log_time=recv_ns)

    def close(self) -> None:
        self.server.stop()


def run(node: node_lib.Node, cfg: BridgeConfig) -> None:
    """Serve until stopped; one odd message is logged, not fatal."""
    try:
        bridge = FoxgloveBridge(cfg.host, cfg.port, node.launch.rig.name)
    except Exception as exc:  # foxglove-sdk raises its own error types for a taken port
        node.log.error(
            "Foxglove live view not started on %s:%d: %s (%s.host, %s.port)",
            cfg.host, cfg.port, exc, node.name, node.name,
        )  # fmt: skip
        raise SystemExit(1) from None
    node.log.info("Foxglove live view: ws://%s:%d", cfg.host, bridge.server.port)
    sm = SubMaster(node.bus, ["**"], queued=["**"])
    try:
        while node.running:
            sm.update(timeout=0.05)
            for topic, recv_ns, msg in sm.drain():
                try:
                    bridge.forward(topic, recv_ns, msg)
                except Exception as exc:  # one odd message must not stop the view
                    node.log.warning("%s: not forwarded to Foxglove: %s", topic, exc)
            node.heartbeat(invalid_messages=sm.invalid_total)
    finally:
        sm.close()
        bridge.close()


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("bridge", BridgeConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        run(node, cfg)


if __name__ == "__main__":
    main()
