"""movex-live: a Foxglove live view of a running movexd, in a process of its own.

  movex-live [--socket PATH] [--host 127.0.0.1] [--port 8765] [--rate HZ]

It asks the daemon's control socket for the recent tick samples (the ``telemetry`` request
``movexctl monitor`` uses, at ``--rate`` requests a second, each for the samples since the
last) and the faults (once a second), and serves them through the Foxglove SDK's WebSocket
server on the channels of :mod:`movexd.tools.topics` (the same as an MCAP export). Open
Foxglove, "Open connection", ``ws://HOST:PORT``, and load docs/foxglove/movexd-layout.json.

The daemon's side of this is what any ``movexctl monitor`` costs: one socket request per
``1/rate`` s, answered on its asyncio thread (the daemon caps such requests at 20 a second in
all); `make bench` measures it (the movexd-live run). Operator events are not on the
socket: they reach Foxglove through the recording (``movex-log export --format mcap``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from movexd.control.client import ControlClient, ControlError, Unreachable, default_socket
from movexd.programs import add_version
from movexd.telemetry.record import FIELDS
from movexd.telemetry.writer import read_clock_pair
from movexd.tools.topics import FAULTS, SIDE_SCHEMAS, tick_message_builder, tick_schemas

__all__ = ["LiveView", "main"]


class LiveView:
    """Polls a daemon and publishes on Foxglove channels. ``poll_once`` is one step."""

    def __init__(self, client: ControlClient, *, host: str = "127.0.0.1", port: int = 8765,
                 max_samples: int = 500, foxglove: Any = None) -> None:
        if foxglove is None:
            try:
                import foxglove  # optional extra
            except ImportError:
                raise SystemExit("movex-live needs foxglove-sdk, which is not installed "
                                 "(pip install 'movexd[live]')") from None
        self.fox = foxglove
        self.client = client
        self.max_samples = max_samples
        self.server = foxglove.start_server(name="movexd", host=host, port=port)
        self.port = self.server.port
        self._fields: tuple[str, ...] | None = None
        self._channels: dict[str, Any] = {}
        self._build: Any = None
        self._since = 0
        self._faults_seen: set[tuple[str, int]] = set()
        self._next_faults = 0.0
        self.published = 0
        self._ensure_channels(FIELDS)

    def _ensure_channels(self, fields: Sequence[str]) -> None:
        fields = tuple(fields)
        if fields == self._fields:
            return
        for ch in self._channels.values():
            ch.close()
        schemas = {**tick_schemas(fields), FAULTS: SIDE_SCHEMAS[FAULTS]}
        self._channels = {t: self.fox.Channel(t, schema=s) for t, s in schemas.items()}
        self._build = tick_message_builder(fields)
        self._fields = fields

    def poll_once(self) -> int:
        """Fetch what is new and publish it; the number of tick samples published."""
        mono, utc, _ = read_clock_pair()
        offset = utc - mono  # this host's clocks: the daemon's, when run beside it
        data = self.client.call("telemetry", max=self.max_samples, since_ns=self._since)
        self._ensure_channels(data.get("fields") or FIELDS)
        assert self._build is not None
        rows = data.get("samples") or []
        for r in rows:
            u = int(r[0]) + offset
            for topic, msg in self._build(r, u):
                self._channels[topic].log(msg, log_time=u)
        if rows:
            self._since = int(rows[-1][0])
        self.published += len(rows)
        now = time.monotonic()
        if now >= self._next_faults:
            self._next_faults = now + 1.0
            faults = self.client.call("faults")
            for f in list(faults.get("active") or []) + list(faults.get("past") or []):
                key = (str(f.get("kind")), int(f.get("t_ns") or 0))
                if key in self._faults_seen:
                    continue
                self._faults_seen.add(key)
                t = key[1]
                self._channels[FAULTS].log({"time_ns": t, "utc_ns": t + offset,
                                            "kind": key[0], "detail": str(f.get("detail")),
                                            "values": {}}, log_time=t + offset)
        return len(rows)

    def run(self, rate_hz: float, stop: threading.Event) -> None:
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        unreachable = False
        while not stop.is_set():
            try:
                self.poll_once()
                if unreachable:
                    print("movex-live: connected to the daemon again", file=sys.stderr)
                unreachable = False
            except (Unreachable, ControlError) as e:
                if not unreachable:
                    print(f"movex-live: {e}; retrying every second", file=sys.stderr)
                unreachable = True
                self.client.close()
                stop.wait(1.0)
                next_t = time.monotonic()
                continue
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self.server.stop()
        self.client.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="movex-live", description=__doc__.split("\n\n")[0])
    add_version(p)
    p.add_argument("--socket", default=None, help="the daemon's control socket "
                                                  "(default $MOVEXD_SOCKET or /run/movexd/"
                                                  "control.sock)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0: any)")
    p.add_argument("--rate", type=float, default=10.0,
                   help="socket requests per second, 1..20 (default 10)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 1.0 <= args.rate <= 20.0:
        print(f"movex-live: --rate {args.rate:g}: allowed 1 to 20 requests a second "
              "(the daemon serves at most 20 in all)", file=sys.stderr)
        return 2
    if not 0 <= args.port <= 65535:
        print(f"movex-live: --port {args.port}: allowed 0 to 65535", file=sys.stderr)
        return 2
    client = ControlClient(args.socket or default_socket(), timeout_s=2.0)
    try:
        view = LiveView(client, host=args.host, port=args.port)
    except SystemExit as e:
        print(e.code, file=sys.stderr)
        return 1
    except OSError as e:  # port taken
        print(f"movex-live: cannot serve on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"movex-live: serving ws://{args.host}:{view.port} from {client.path}", flush=True)
    try:
        view.run(args.rate, stop)
    finally:
        view.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
