"""``acch-servo acch IMAGE.png``: the ACCH summary of an image."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from services.errors import UsageError

from .histogram import DEFAULT_N_ANGLE_BINS, DEFAULT_RADIUS, acch, pair_colors
from .palette import Palette, PaletteError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image", type=Path, help="an RGB image file (PNG, JPEG, ...)")
    parser.add_argument("--palette", type=Path, default=None,
                        help="palette .npz to label with (default: fit one to this image)")
    parser.add_argument("--n-colors", type=int, default=20, help="colours when fitting (default 20)")
    parser.add_argument("--n-angle-bins", type=int, default=DEFAULT_N_ANGLE_BINS)
    parser.add_argument("--radius", type=float, default=DEFAULT_RADIUS,
                        help=f"co-occurrence radius in pixels (default {DEFAULT_RADIUS})")
    parser.add_argument("--top", type=int, default=5, help="colour pairs to list (default 5)")


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise UsageError(f"image {path} does not exist")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UsageError(f"image {path} could not be decoded; give a PNG or JPEG file")
    return np.ascontiguousarray(bgr[..., ::-1])


def run(args: argparse.Namespace) -> int:
    if args.n_colors < 1 or args.n_colors > 254:
        raise UsageError(f"--n-colors must be in 1..254, got {args.n_colors}")
    if args.n_angle_bins < 1:
        raise UsageError(f"--n-angle-bins must be >= 1, got {args.n_angle_bins}")
    if not args.radius >= 1:
        raise UsageError(f"--radius must be >= 1 pixel, got {args.radius}")
    rgb = read_rgb(args.image)
    if args.palette is not None:
        try:
            palette = Palette.load(args.palette)
        except PaletteError as exc:
            raise UsageError(str(exc)) from None
        source = f"{args.palette} ({palette.n_colors} colours, digest {palette.digest})"
    else:
        palette = Palette.fit([rgb], n_colors=args.n_colors, seed=0)
        source = f"fitted to this image ({palette.n_colors} colours, digest {palette.digest})"
    labels = palette.labels(rgb)
    hist = acch(labels, palette.n_colors, args.n_angle_bins, args.radius)
    used = np.unique(labels)
    n_bins = args.n_angle_bins
    per_pair = hist.reshape(-1, n_bins).sum(axis=1)
    print(f"image      {args.image} ({rgb.shape[1]}x{rgb.shape[0]})")
    print(f"palette    {source}")
    print(f"colours    {len(used)} of {palette.n_colors} used")
    print(f"acch       {hist.size} bins, {np.count_nonzero(hist)} non-zero, radius {args.radius:g} px")
    print(f"top {args.top} colour pairs (share of pixel pairs, dominant angle bin):")
    for rank, pair in enumerate(np.argsort(-per_pair, kind="stable")[:args.top], start=1):
        if per_pair[pair] <= 0:
            break
        i, j = pair_colors(int(pair), palette.n_colors)
        angle_bin = int(np.argmax(hist[pair * n_bins:(pair + 1) * n_bins]))
        lo = angle_bin * 180 / n_bins
        rgb_i = tuple(int(round(v)) for v in palette.rgb_means[i])
        rgb_j = tuple(int(round(v)) for v in palette.rgb_means[j])
        print(f"  {rank}. colours {i:2d}-{j:2d}  {per_pair[pair]:6.2%}  "
              f"angle {lo:5.1f}-{lo + 180 / n_bins:5.1f} deg  rgb {rgb_i} / {rgb_j}")
    return 0


if __name__ == "__main__":   # python -m services.acch IMAGE: the same as acch-servo acch IMAGE
    import sys

    from services.cli import main
    sys.exit(main(["acch", *sys.argv[1:]]))
