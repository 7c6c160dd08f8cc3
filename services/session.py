"""Zenoh sessions: the flags every service shares, and the inbox that subscriber and queryable
callbacks feed and a service's loop dispatches from (callbacks only queue: no zenoh call runs
inside one).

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
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from protocol import keys
from protocol.messages import ProtocolError, count, encode, encoding_of
from protocol.signing import Signer, Verifier
from services.errors import UsageError, one_sentence
from services.secrets import VIEWER, Identity

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DROP_WAIT_US = 100
BLOCK_WAIT_BEFORE_CLOSE_US = 60_000_000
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
    group.add_argument("--secrets", metavar="FOLDER", type=Path, default=None,
                       help="the run's keys and logins (acch-servo train makes them in RUN/secrets; "
                            "acch-servo secrets for a deployment): log in to the router, sign as this "
                            "service, take only messages their signer may send; without it the run is open")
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


def session_args(argv: list[str]) -> argparse.Namespace:
    """The shared flags parsed from ``argv``, as a service would parse them (``train`` uses it
    for its own client session)."""
    parser = argparse.ArgumentParser(add_help=False)
    add_session_arguments(parser)
    return parser.parse_args(argv)


def session_config(args: argparse.Namespace):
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
    if args.config is None:
        # latest-wins messages (Q-tables, codebooks) toward a congested link are dropped at once:
        # zenoh's defaults wait 1 ms a message and 50 ms a fragmented one, and that wait stalls
        # the sender (and, at a router, the link it forwards from) behind one slow subscriber
        conf.insert_json5("transport/link/tx/queue/congestion_control/drop",
                          json.dumps({"wait_before_drop": DROP_WAIT_US,
                                      "max_wait_before_drop_fragments": DROP_WAIT_US}))
        # lossless messages (transitions) toward a peer that is alive but not reading: zenoh
        # closes the link after 5 s by default, and what its queue held is lost; a learner
        # starved that long on a loaded machine lost 1,047 of 10,001 messages so. Wait a minute
        # (a dead peer's link still ends at once, or at its 10 s lease)
        block_config(conf)
    return conf


def block_config(conf) -> None:
    """How long a blocking (lossless) message may wait for a peer that does not read before
    zenoh closes the link to it: a minute, where zenoh's default is 5 s."""
    conf.insert_json5("transport/link/tx/queue/congestion_control/block",
                      json.dumps({"wait_before_close": BLOCK_WAIT_BEFORE_CLOSE_US}))


def identity(args: argparse.Namespace, role: str, name: str | None = None) -> Identity:
    """The identity ``--secrets`` gives this service: signing as ``name`` (None: a read-only
    client, the viewer); one sentence when a file is missing, loose or malformed. Without
    ``--secrets`` the run is open, and ``open_session`` warns of it."""
    folder = getattr(args, "secrets", None)
    try:
        return Identity.load(folder, name or VIEWER, signs=name is not None)
    except ValueError as exc:
        raise UsageError(f"--secrets: {exc}") from None


def open_session(args: argparse.Namespace, role: str, extra: dict[str, str] | None = None,
                 login: Identity | None = None):
    """Open a zenoh session from the flags (and ``extra`` config paths, JSON5 text; ``login``'s
    user and password), with one clear sentence when it cannot."""
    import zenoh

    conf = session_config(args)
    if login is not None and login.usrpwd is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(login.usrpwd))
    for path, value in (extra or {}).items():
        try:
            conf.insert_json5(path, value)
        except Exception as exc:  # noqa: BLE001 - zenoh reports one error type per cause
            raise UsageError(f"the {path} configuration could not be read: {one_sentence(exc)}") from None
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001
        where = ", ".join(args.connect or [DEFAULT_ROUTER]) if (args.mode or args.default_mode) == "client" \
            else ", ".join(args.listen or ["the default endpoint"])
        message = str(exc).split(" at /")[0]
        if "Address already in use" in message:
            raise UsageError(f"{role} cannot listen on {where}: the port is in use (another router or "
                             "program listens there); stop it or give another -l") from None
        hint = ("is the router running (acch-servo router), and is the port free?" if login is None or login.open
                else "is the router running, and was it started with these --secrets?")
        if login is None or login.open:
            hint += " (a router started with --secrets admits only its run's users: give --secrets FOLDER)"
        raise UsageError(f"{role} could not open a zenoh session ({where}): {message}; {hint}") from None
    if login is not None and login.open and login.signs:
        print(f"{role}: warning: no --secrets: this run is open (nothing is signed or checked; any process "
              "that reaches the router can speak for any service)", file=sys.stderr, flush=True)
    return session


def put(publisher, message, signer: Signer | None = None) -> None:
    """Publish one message, with the encoding that names its format and kind (and, with a
    ``signer``, its signature in the attachment)."""
    payload = encode(message)
    attachment = signer.attachment(str(publisher.key_expr), payload) if signer is not None else None
    publisher.put(payload, encoding=zenoh_encoding(message.kind), attachment=attachment)


def reply(query, key: str, message, signer: Signer | None = None) -> None:
    """Answer a query with one message (a snapshot in parts answers several times)."""
    payload = encode(message)
    attachment = signer.attachment(key, payload) if signer is not None else None
    query.reply(key, payload, encoding=zenoh_encoding(message.kind), attachment=attachment)


def authentic(verifier: Verifier | None, key: str, payload: bytes, attachment: bytes | None,
              rejected: dict | None) -> bool:
    """Whether the run's keys vouch for this message (always, for an open run); a refusal is
    counted in ``rejected`` by its reason."""
    if verifier is None:
        return True
    try:
        verifier.signer(key, payload, attachment)
        return True
    except ProtocolError as exc:
        if rejected is not None:
            count(rejected, exc.reason)
        return False


def attachment_of(sample) -> bytes | None:
    return sample.attachment.to_bytes() if sample.attachment is not None else None


def zenoh_encoding(kind: str):
    """The zenoh.Encoding of a message kind (made once)."""
    import zenoh

    if kind not in _ZENOH_ENCODINGS:
        _ZENOH_ENCODINGS[kind] = zenoh.Encoding(encoding_of(kind))
    return _ZENOH_ENCODINGS[kind]


_ZENOH_ENCODINGS: dict = {}


def query_payloads(session, key: str, timeout: float, verifier: Verifier | None = None,
                   rejected: dict | None = None):
    """Every reply's payload to ``session.get(key)``, none merged away (a snapshot answered in
    chunks or parts comes as several replies on one key, which zenoh's default consolidation
    would reduce to the last); with a ``verifier``, only those its signer may send."""
    import zenoh

    for reply in session.get(key, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            payload = reply.ok.payload.to_bytes()
            if authentic(verifier, str(reply.ok.key_expr), payload, attachment_of(reply.ok), rejected):
                yield payload


@dataclass(frozen=True)
class Item:
    """One thing a callback received: a sample (``kind`` "put" or "delete", with its payload)
    or a query (``kind`` "query", with the query to answer)."""
    tag: str
    kind: str
    key: str
    payload: bytes = b""
    query: Any = None


class Inbox:
    """Subscriber and queryable callbacks put ``Item``s here; the service's loop dispatches them.

    With a ``verifier`` (the run's keys), a message its signer may not send is dropped in the
    callback and counted in ``rejected`` by its reason (liveliness changes carry no signature).
    Bounded in bytes (payload sizes, ``max_bytes``, 64 MiB by default). What a callback does
    when the inbox is full depends on its tag: a *lossless* tag (transitions) waits, so zenoh's
    receive path stops and reliable publishers with congestion control BLOCK wait, and nothing
    is lost; a *latest-wins* tag (``callback(tag, drop_when_full=True)``: Q-tables, codebooks,
    statuses) drops the sample and counts it in ``dropped``; its owner catches up by version.
    """

    def __init__(self, max_bytes: int = 64 * 1024 * 1024, verifier: Verifier | None = None,
                 rejected: dict | None = None):
        self.verifier = verifier
        self.rejected = rejected if rejected is not None else {}
        self.verify_seconds = 0.0      # CPU spent checking signatures (the learner reports it)
        self.queue: queue.Queue = queue.Queue()
        self.closed = threading.Event()
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.dropped: dict[str, int] = {}
        self._room = threading.Condition()

    def _put(self, item: Item, drop_when_full: bool = False) -> None:
        size = len(item.payload)
        with self._room:
            while not self.closed.is_set() and self.bytes and self.bytes + size > self.max_bytes:
                if drop_when_full:
                    self.dropped[item.tag] = self.dropped.get(item.tag, 0) + 1
                    return
                self._room.wait(0.1)
            if self.closed.is_set():
                return
            self.bytes += size
        self.queue.put(item)

    def callback(self, tag: str, drop_when_full: bool = False):
        """For ``declare_subscriber`` (samples, liveliness changes included)."""
        def on_sample(sample) -> None:
            kind = "delete" if str(sample.kind).endswith("DELETE") else "put"
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            if self.verifier is not None and keys.parse_alive(key) is None:
                started = time.thread_time()       # this thread's CPU: not its wait for the GIL
                ok = authentic(self.verifier, key, payload, attachment_of(sample), self.rejected)
                self.verify_seconds += time.thread_time() - started
                if not ok:
                    return
            self._put(Item(tag, kind, key, payload), drop_when_full)
        return on_sample

    def query_callback(self, tag: str):
        """For ``declare_queryable``: the loop answers (``item.query.reply``) and drops the query."""
        def on_query(query) -> None:
            self._put(Item(tag, "query", str(query.key_expr), query=query))
        return on_query

    def get(self, timeout: float) -> Item | None:
        try:
            item = self.queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if item.payload:
            with self._room:
                self.bytes -= len(item.payload)
                self._room.notify_all()
        return item

    def dispatch(self, handlers: dict[str, Callable[[Item], None]], timeout: float = 0.0,
                 budget_s: float | None = None) -> int:
        """Hand every waiting item to the handler of its tag (waiting up to ``timeout`` for the
        first), for at most ``budget_s`` seconds; returns how many were handled."""
        handled = 0
        until = None if budget_s is None else time.monotonic() + budget_s
        item = self.get(timeout)
        while item is not None:
            handlers[item.tag](item)
            handled += 1
            if until is not None and time.monotonic() >= until:
                break
            item = self.get(0)
        return handled

    def close(self) -> None:
        self.closed.set()
        with self._room:      # unblock a callback waiting for room
            self._room.notify_all()
