"""Zenoh sessions: the flags every service shares, and an inbox fed by subscriber callbacks.

Flags as in zenoh-python's examples: ``-m/--mode``, ``-e/--connect``, ``-l/--listen``,
``-c/--config``, ``--no-multicast-scouting``, plus ``--run-id``. Defaults keep everything on
this machine: clients connect to ``tcp/127.0.0.1:7447`` (the router ``acch-servo router``
listens there), multicast scouting is off, a peer listens on 127.0.0.1 only. A ``-c`` file is
read as zenoh's own JSON5 config and passed through; flags given beside it override its keys.
"""

from __future__ import annotations

import argparse
import json
import queue
import re
import threading
from pathlib import Path

from protocol import keys
from services.errors import UsageError

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


def add_session_arguments(parser: argparse.ArgumentParser, default_run_id: str = "default",
                          default_mode: str = "client") -> None:
    group = parser.add_argument_group("zenoh session")
    group.add_argument("-m", "--mode", choices=["client", "peer", "router"], default=None,
                       help=f"zenoh session mode (default {default_mode})")
    group.add_argument("-e", "--connect", metavar="ENDPOINT", action="append", default=None,
                       help=f"endpoint to connect to, repeatable (default {DEFAULT_ROUTER} for clients)")
    group.add_argument("-l", "--listen", metavar="ENDPOINT", action="append", default=None,
                       help="endpoint to listen on, repeatable (default: none for clients, "
                            "127.0.0.1 for peers and routers)")
    group.add_argument("-c", "--config", metavar="FILE", type=Path, default=None,
                       help="a zenoh JSON5 configuration file, passed through (TLS, auth, ...)")
    group.add_argument("--no-multicast-scouting", action="store_true",
                       help="disable multicast scouting (already the default; kept for zenoh compatibility)")
    group.add_argument("--multicast-scouting", action="store_true",
                       help="enable multicast scouting (it reaches beyond this machine)")
    group.add_argument("--run-id", default=default_run_id,
                       help=f"run id: every key lives under acchservo/<run-id>/ (default {default_run_id!r})")
    parser.set_defaults(default_mode=default_mode)


def check_endpoint(endpoint: str) -> str:
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise UsageError(f"endpoint {endpoint!r} is not a zenoh locator such as tcp/127.0.0.1:7447")
    if endpoint.startswith(("tcp/", "udp/", "tls/", "quic/", "ws/")):
        address = endpoint.split("/", 1)[1].split("#")[0]
        host, sep, port = address.rpartition(":")
        if not sep or not port.isdigit() or not 0 <= int(port) <= 65535 or not host:
            raise UsageError(f"endpoint {endpoint!r} needs HOST:PORT with a port in 0..65535")
    return endpoint


def session_config(args: argparse.Namespace, role: str | None = None):
    """A zenoh.Config from the shared flags (and the -c file, if any)."""
    import zenoh

    try:
        keys.check_chunk("run id", args.run_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    mode = args.mode or getattr(args, "default_mode", "client")
    if args.config is not None:
        if not args.config.is_file():
            raise UsageError(f"zenoh config file {args.config} does not exist")
        try:
            conf = zenoh.Config.from_file(str(args.config))
        except Exception as exc:  # noqa: BLE001 - zenoh reports one error type per cause
            raise UsageError(f"zenoh config file {args.config} could not be read: {exc}") from None
    else:
        conf = zenoh.Config()
    connect = [check_endpoint(e) for e in (args.connect or [])]
    listen = [check_endpoint(e) for e in (args.listen or [])]
    if args.mode is not None or args.config is None:
        conf.insert_json5("mode", json.dumps(mode))
    if args.config is None or connect:
        if not connect and mode == "client":
            connect = [DEFAULT_ROUTER]
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
    if args.config is None or listen:
        if not listen and mode in ("peer", "router"):
            listen = ["tcp/127.0.0.1:0"] if mode == "peer" else [DEFAULT_ROUTER]
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
    if args.config is None or args.multicast_scouting or args.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(args.multicast_scouting)))
    if args.config is None and mode != "router":
        # wait up to 15 s for the router at start-up, then retry fast after a restart
        conf.insert_json5("connect/timeout_ms", "15000")
        conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 1000, '
                                           '"period_increase_factor": 2}')
    return conf


def open_session(args: argparse.Namespace, role: str):
    """Open a zenoh session from the flags, with one clear sentence when it cannot."""
    import zenoh

    conf = session_config(args, role)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001
        where = ", ".join(args.connect or [DEFAULT_ROUTER]) if (args.mode or args.default_mode) == "client" \
            else ", ".join(args.listen or ["the default endpoint"])
        message = str(exc).split(" at /")[0]
        if "Address already in use" in message:
            raise UsageError(f"{role} cannot listen on {where}: the port is in use (another router or "
                             "program listens there); stop it or give another -l") from None
        raise UsageError(f"{role} could not open a zenoh session ({where}): {message}; "
                         "is the router running (acch-servo router), and is the port free?") from None


class Inbox:
    """Subscriber callbacks put (tag, payload bytes) here; the service's loop takes them.

    Bounded: when the loop falls behind, the callback blocks, zenoh's receive path stops
    and reliable publishers with congestion control BLOCK wait; nothing is dropped.
    """

    def __init__(self, maxsize: int = 20000):
        self.queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.closed = threading.Event()

    def callback(self, tag: str):
        def on_sample(sample) -> None:
            if self.closed.is_set():
                return
            self.queue.put((tag, sample.payload.to_bytes(), str(sample.key_expr), sample.kind))
        return on_sample

    def get(self, timeout: float):
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed.set()
        while True:  # unblock a callback waiting on a full queue
            try:
                self.queue.get_nowait()
            except queue.Empty:
                return
