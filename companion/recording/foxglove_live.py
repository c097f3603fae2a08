"""Live view: serve the recorder's channels to the Foxglove app over WebSocket (``--foxglove``).

:class:`FoxgloveLive` wraps a ``foxglove-sdk`` WebSocket server (``foxglove.start_server``) with a
private :class:`foxglove.Context`, so nothing else in the process logs into it. The
:class:`~companion.recording.mcap_recorder.McapRecorder` feeds it from its writer thread, after
the JSON encoding it does for the MCAP file anyway: every channel of the recording is advertised
with the same topic, schema name and JSON schema, and every message goes out as the same JSON
bytes with the same ``log_time``. So the live view is off the control path like the recording
(``log()`` on the control loop only appends to the recorder's queue) and costs one call into the
SDK's Rust core per message; a slow client loses its oldest messages (SDK backlog), it never
blocks the writer.

The SDK is an optional import: :func:`open_live` raises :class:`LiveViewError` with a one-line
message when it is missing or the port cannot be bound.
"""

from __future__ import annotations

import logging
from typing import Any

from companion.errors import CompanionError

log = logging.getLogger(__name__)

__all__ = ["FoxgloveLive", "LiveViewError", "open_live", "parse_host_port", "DEFAULT_HOST"]

DEFAULT_HOST = "127.0.0.1"


class LiveViewError(CompanionError):
    """The live view cannot start (foxglove-sdk missing, bad address, port in use)."""


def parse_host_port(spec: str) -> tuple[str, int]:
    """``"8765"`` -> (127.0.0.1, 8765); ``"0.0.0.0:8765"``; ``"[::1]:8765"``. Port 0: a free port."""
    s = str(spec).strip()
    host, sep, port_s = s.rpartition(":")
    if not sep:
        host, port_s = DEFAULT_HOST, s
    host = host.strip("[]") or DEFAULT_HOST
    try:
        port = int(port_s)
    except ValueError:
        raise LiveViewError(f"--foxglove {spec!r}: expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765") from None
    if not 0 <= port <= 65535:
        raise LiveViewError(f"--foxglove {spec!r}: port must be 0..65535")
    return host, port


class FoxgloveLive:
    """A running Foxglove WebSocket server and the channels advertised on it.

    Not thread-safe by itself: the recorder calls :meth:`channel` and :meth:`log` from its one
    writer thread. :meth:`close_channels` unadvertises (end of one recording; the server may serve
    the next one, e.g. ``demo --compare``); :meth:`stop` stops the server.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 8765, *, name: str = "slope-lander",
                 message_backlog_size: int | None = None) -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveViewError("--foxglove needs the foxglove-sdk package "
                                "(pip install 'foxglove-sdk>=0.30')") from None
        self._fg = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                message_backlog_size=message_backlog_size)
        except Exception as exc:  # noqa: BLE001 (the SDK raises its own error types for bind errors)
            raise LiveViewError(f"cannot start the Foxglove server on {host}:{port}: {exc}") from None
        self.host = host
        self._channels: dict[str, Any] = {}
        self.sent = 0
        self.errors = 0
        self._stopped = False

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def app_url(self) -> str | None:
        """The Foxglove app link that opens this connection (from the SDK)."""
        try:
            return self.server.app_url()
        except Exception:  # noqa: BLE001
            return None

    def channel(self, topic: str, schema_name: str, schema_data: bytes) -> Any:
        """Advertise ``topic`` (JSON messages, jsonschema ``schema_data``); returns a handle for :meth:`log`."""
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        fg = self._fg
        try:
            ch = fg.Channel(topic, message_encoding="json", context=self.context,
                            schema=fg.Schema(name=schema_name, encoding="jsonschema", data=schema_data))
        except Exception as exc:  # noqa: BLE001 (the live view must never stop the recording)
            self.errors += 1
            log.warning("foxglove live view: cannot advertise %s: %s", topic, exc)
            ch = False
        self._channels[topic] = ch
        return ch

    def log(self, ch: Any, data: bytes, t_ns: int) -> None:
        """Send one encoded message (no-op for a channel that could not be created)."""
        if not ch:
            return
        try:
            ch.base.log(data, t_ns)
            self.sent += 1
        except Exception as exc:  # noqa: BLE001
            self.errors += 1
            if self.errors <= 5:
                log.warning("foxglove live view: cannot send on %s: %s", ch.topic(), exc)

    def close_channels(self) -> None:
        """Unadvertise every channel (the recording they belong to has ended)."""
        for ch in self._channels.values():
            if ch:
                try:
                    ch.close()
                except Exception:  # noqa: BLE001
                    pass
        self._channels.clear()

    def stop(self) -> None:
        """Unadvertise and stop the server. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self.close_channels()
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def open_live(spec: str) -> FoxgloveLive:
    """Start the live view from a ``--foxglove [HOST:]PORT`` value."""
    host, port = parse_host_port(spec)
    return FoxgloveLive(host, port)
