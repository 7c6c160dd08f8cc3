"""``acch-servo watch``: the live status of a running system, from any machine that reaches it.

Subscribes to ``acchservo/<run>/monitor/status`` and redraws a small terminal view on every
status (twice a second); ``--once`` prints the first status and exits. Ctrl-C to leave. A status
is shown only when it is news: newer than the one shown, not stamped ahead of this clock nor a
minute before it (``protocol.messages.not_news``): a router replaying an old status cannot pass
it off as the run's; what it refused, and what the monitor refused, are on the last lines.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time

from protocol import keys
from protocol.messages import MonitorStatus, ProtocolError, count, decode, not_news
from services.errors import UsageError
from services.records import live_view
from services.session import add_session_arguments, attachment_of, authentic, identity, open_session


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--once", action="store_true", help="print one status and exit")
    parser.add_argument("--timeout", type=float, default=30.0,
                        help="give up after this many seconds without a status (default 30)")
    live_view.add_arguments(parser)
    add_session_arguments(parser)


def render(status: MonitorStatus, refused: dict[str, int] | None = None) -> str:
    pct = lambda v: "-" if v is None else f"{v:.0%}"  # noqa: E731
    deg = lambda v: "-" if v is None else f"{v:.2f} deg"  # noqa: E731
    lag = status.policy_lag
    lines = [
        f"run {status.run_id}   {time.strftime('%H:%M:%S', time.localtime(status.wall_time))}"
        f"   {'CONVERGED' if status.converged else 'training'}",
        f"episodes {status.episodes}   success {pct(status.success_rate)}   mean grasp error "
        f"{deg(status.mean_roll_error_deg)}   (last {status.window})",
        f"states {status.n_states}   Q version {status.q_version}   max |dQ| "
        f"{'-' if status.max_abs_dq is None else f'{status.max_abs_dq:.4f}'}   transitions applied "
        f"{status.transitions_applied}",
        f"env steps/s {status.env_steps_per_s:.0f}   episodes/s {status.episodes_per_s:.2f}   policy lag "
        + (f"p50 {lag['p50']:.0f} p99 {lag['p99']:.0f} max {lag['max']:.0f} versions" if lag else "-"),
        f"actors alive: {', '.join(status.actors_alive) or 'none'}",
        *(f"STOPPED {service}: {sentence}" for service, sentence in status.errors.items()),
    ]
    for actor, figures in sorted(status.per_actor.items()):
        lines.append(f"  actor {actor}: {figures['episodes']:.0f} episodes, "
                     f"{figures['env_steps_per_s']:.0f} steps/s, {figures['episodes_per_s']:.2f} episodes/s")
    counted = lambda reasons: ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) or "none"  # noqa: E731
    lines.append(f"refused by the monitor: {counted(status.rejected)}")
    if refused is not None:
        lines.append(f"refused by this watch: {counted(refused)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0, got {args.timeout}")
    inbox: queue.Queue = queue.Queue(maxsize=100)

    login = identity(args, "watch")

    def on_status(sample) -> None:
        payload = sample.payload.to_bytes()
        if not authentic(login.verifier, str(sample.key_expr), payload, attachment_of(sample), refused):
            return      # with --secrets: a status the monitor did not sign
        try:
            inbox.put_nowait(payload)
        except queue.Full:
            pass
    tty = sys.stdout.isatty() and not args.once
    viewer = live_view.from_args(args, "watch")     # the learning curve, in Rerun
    refused: dict[str, int] = {}
    shown = None                # the stamp of the status shown last
    with open_session(args, "watch", login=login) as session:
        sub = session.declare_subscriber(keys.monitor_status(args.run_id), on_status)
        try:
            last = time.time()
            while True:
                try:
                    payload = inbox.get(timeout=0.5)
                except queue.Empty:
                    if time.time() - last > args.timeout:
                        raise UsageError(f"no status on {keys.monitor_status(args.run_id)} for "
                                         f"{args.timeout:g} s; is a monitor running with --run-id {args.run_id}?")
                    continue
                try:
                    status = decode(payload, MonitorStatus, run_id=args.run_id)
                except ProtocolError as exc:
                    count(refused, exc.reason)
                    continue
                reason = not_news(status.wall_time, shown)
                if reason:
                    count(refused, reason)
                    continue
                shown, last = status.wall_time, time.time()
                if viewer is not None:
                    viewer.on_learning(status.episodes, {
                        "success_rate": status.success_rate, "mean_roll_error_deg": status.mean_roll_error_deg,
                        "states": status.n_states, "env_steps_per_s": status.env_steps_per_s,
                        "max_abs_dq": status.max_abs_dq}, int(status.wall_time * 1e9))
                text = render(status, refused)
                print(("\033[H\033[2J" + text) if tty else text + "\n", flush=True)
                if args.once:
                    return 0
        except KeyboardInterrupt:
            return 0
        finally:
            sub.undeclare()
            if viewer is not None:
                viewer.close()
