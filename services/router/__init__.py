"""``acch-servo router``: zenoh's own router, run from Python (no zenohd needed).

Listens on ``tcp/127.0.0.1:7447`` unless ``-l`` says otherwise; runs until SIGTERM/SIGINT. With
``--secrets FOLDER`` (``services/secrets.py``) it admits only the run's users, each allowed to
send exactly what its role sends and nothing else (deny by default); ``--log-access`` logs every
access decision it takes.
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from services.errors import UsageError
from services.lifecycle import stop_on_signals
from services.secrets import router_auth
from services.session import add_session_arguments, open_session


ACCESS_LOG = "zenoh::net::routing::interceptor::access_control"   # the module whose trace lines --log-access keeps


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--access-control", type=Path, default=None, metavar="FILE",
                        help="a zenoh access_control block (JSON5), e.g. deploy/zenoh/access-control.json5: "
                             "which user may publish on which keys")
    parser.add_argument("--log-access", action="store_true",
                        help="log every access decision the router takes, zenoh's own lines: '... Username(actor.0) "
                             "... is unauthorized to Put (ingress) on acchservo/RUN/qtable' (for debugging the rules)")
    add_session_arguments(parser, default_mode="router")


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    stop_on_signals(stop.set)
    args.mode = args.mode or "router"
    extra = {}
    if args.secrets is not None:
        try:
            extra.update(router_auth(args.secrets))     # its login, the run's users, their rules
        except ValueError as exc:
            raise UsageError(f"--secrets: {exc}") from None
    if args.access_control is not None:
        if not args.access_control.is_file():
            raise UsageError(f"--access-control {args.access_control} does not exist")
        extra["access_control"] = args.access_control.read_text()
    if args.log_access:
        import os

        import zenoh
        os.environ["RUST_LOG"] = f"error,{ACCESS_LOG}=trace"
        zenoh.init_log_from_env_or("error")
    with open_session(args, "router", extra) as session:
        if args.secrets is None:
            print("router: warning: no --secrets: any process that reaches this router may connect and publish "
                  "on any key", file=sys.stderr, flush=True)
        endpoints = ", ".join(args.listen) if args.listen else \
            (f"the endpoints of {args.config}" if args.config else "tcp/127.0.0.1:7447")
        print(f"router: listening on {endpoints} (zenoh id {session.zid()})", flush=True)
        while not stop.wait(0.5):
            pass
    print("router: stopped", flush=True)
    return 0
