"""A live view in Rerun: ``--rerun [URL]`` streams to a running viewer (``rerun`` on this or
another machine; default its local address), ``--rerun-save FILE.rrd`` writes a recording the
viewer opens later (both may be given).

What it shows, on the ``step`` timeline (and wall-clock time): the camera image
(``camera/image``), the labelled image in the palette's colours (``camera/labels``), the state's
ACCH (``acch``), the Q-values of the current state (``q_values``), the arm's commanded pose and
measured joints (``pose/...``, ``joints/...``), the errors where they are known (``errors/...``),
and, from ``acch-servo watch``, the learning curve (``learning/...``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from services.errors import UsageError

DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rerun", nargs="?", const=DEFAULT_VIEWER, default=None, metavar="URL",
                        help=f"stream a live view to a Rerun viewer (default {DEFAULT_VIEWER})")
    parser.add_argument("--rerun-save", type=Path, default=None, metavar="FILE.rrd",
                        help="write the live view to a Rerun recording")


def from_args(args: argparse.Namespace, name: str, palette_colours=None) -> "LiveView | None":
    if args.rerun is None and args.rerun_save is None:
        return None
    if args.rerun_save is not None:
        if args.rerun_save.suffix != ".rrd":
            raise UsageError(f"--rerun-save {args.rerun_save}: give a file name ending in .rrd")
        if not args.rerun_save.parent.is_dir():
            raise UsageError(f"--rerun-save {args.rerun_save}: folder {args.rerun_save.parent} does not exist")
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise UsageError("--rerun and --rerun-save need the Rerun SDK: pip install 'acch-servo[view]' "
                         "(or pip install rerun-sdk)") from None
    return LiveView(name, args.rerun, args.rerun_save, palette_colours)


class LiveView:
    """A Rerun recording stream of its own; a cell's listener and the controller's."""

    def __init__(self, name: str, url: str | None, save: Path | None, palette_colours=None):
        import rerun as rr
        self.rr = rr
        self.stream = rr.RecordingStream(f"acch-servo-{name}")
        sinks = []
        if save is not None:
            sinks.append(rr.FileSink(str(save)))
        if url is not None:
            sinks.append(rr.GrpcSink(url))
        self.stream.set_sinks(*sinks)
        self.step = 0
        if palette_colours is not None:
            colours = np.asarray(palette_colours, np.float64)
            colours = (np.clip(colours, 0, 1) * 255).astype(np.uint8) if colours.max() <= 1.0 else colours.astype(np.uint8)
            self.stream.log("camera/labels", rr.AnnotationContext(
                [(k, f"colour {k}", tuple(int(c) for c in colour)) for k, colour in enumerate(colours)]), static=True)

    def _time(self, ns: int) -> None:
        self.stream.set_time("step", sequence=self.step)
        self.stream.set_time("time", timestamp=ns * 1e-9)

    def on_image(self, rgb: np.ndarray, ns: int) -> None:
        self._time(ns)
        self.stream.log("camera/image", self.rr.Image(rgb))

    def on_joints(self, names, positions, ns: int) -> None:
        self._time(ns)
        for name, q in zip(names, positions):
            self.stream.log(f"joints/{name}", self.rr.Scalars(float(np.degrees(q))))

    def on_command(self, names, positions, duration_s: float, ns: int) -> None:
        self._time(ns)
        self.stream.log("command/duration_s", self.rr.Scalars(float(duration_s)))

    def on_step(self, step: dict, ns: int, labels: np.ndarray | None = None, acch: np.ndarray | None = None) -> None:
        """One decision: its pose, Q-values, errors (and the labelled image and ACCH it came from)."""
        rr = self.rr
        self._time(ns)
        if labels is not None:
            self.stream.log("camera/labels", rr.SegmentationImage(np.asarray(labels, np.uint8)))
        if acch is not None:
            self.stream.log("acch", rr.BarChart(np.asarray(acch, np.float64)))
        self.stream.log("q_values", rr.BarChart(np.asarray(step["q_values"], np.float64)))
        self.stream.log("pose/elevation_deg", rr.Scalars(float(step["elevation_deg"])))
        self.stream.log("pose/roll_deg", rr.Scalars(float(step["roll_deg"])))
        self.stream.log("state", rr.TextLog(f"step {step['step']} {step['phase']}: state {step['state']}, "
                                            f"action {step['action']}"))
        for key in ("roll_error_deg", "position_error_mm"):
            value = step.get(key)
            if value is not None and np.isfinite(value):
                self.stream.log(f"errors/{key}", rr.Scalars(float(value)))
        self.step += 1

    def on_learning(self, episodes: int, figures: dict, ns: int) -> None:
        """``acch-servo watch``: the monitor's windows, as a learning curve over episodes."""
        self.stream.set_time("episodes", sequence=int(episodes))
        self.stream.set_time("time", timestamp=ns * 1e-9)
        for key, value in figures.items():
            if value is not None and np.isfinite(value):
                self.stream.log(f"learning/{key}", self.rr.Scalars(float(value)))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()
