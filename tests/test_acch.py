"""The ACCH library: exact definition, symmetry, palette, distances, bad input."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from services.acch import (Palette, PaletteError, acch, acch_length, acch_reference, chi2,
                           intersection, l1, nearest, normalize_colors, pair_colors, pair_index,
                           pairwise, disk_mask)


def synthetic_rgb(seed=0, size=200):
    """A colourful test picture: overlapping rotated rectangles of 13 colours plus noise.

    The only achromatic colours are black and mid grey (6x apart in intensity): white beside
    grey is left out on purpose, since white under 0.6x light *is* light grey to any
    brightness-robust colour space (see services/acch/colors.py).
    """
    rng = np.random.default_rng(seed)
    colours = np.array([[230, 30, 30], [30, 160, 40], [40, 60, 210], [240, 220, 40],
                        [20, 20, 20], [240, 130, 20], [150, 40, 180],
                        [30, 200, 200], [120, 120, 120], [200, 90, 140], [100, 60, 20],
                        [170, 220, 120], [60, 20, 90]], dtype=np.uint8)
    img = np.full((size, size, 3), 128, np.uint8)
    for _ in range(40):
        box = cv2.boxPoints(((rng.uniform(0, size), rng.uniform(0, size)),
                             (rng.uniform(8, 70), rng.uniform(8, 70)), rng.uniform(0, 180)))
        cv2.fillPoly(img, [box.astype(np.int32)], colours[rng.integers(len(colours))].tolist())
    noise = rng.normal(0, 3, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("shape,radius,n_colors", [
    ((13, 17), 4.2, 20), ((20, 20), 1, 3), ((9, 31), 2.5, 7), ((30, 24), 5, 20),
    ((4, 4), 6, 2), ((1, 12), 3, 4), ((25, 25), 4.2, 1)])
@pytest.mark.parametrize("with_mask", [False, True])
def test_acch_equals_plain_loop_reference(shape, radius, n_colors, with_mask):
    rng = np.random.default_rng(hash((shape, radius, n_colors)) % 2**32)
    labels = rng.integers(0, n_colors, shape).astype(np.uint8)
    mask = rng.random(shape) > 0.3 if with_mask else None
    fast = acch(labels, n_colors, 10, radius, mask)
    slow = acch_reference(labels, n_colors, 10, radius, mask)
    assert fast.dtype == np.float32 and fast.shape == (acch_length(n_colors, 10),)
    np.testing.assert_array_equal(fast, slow)


def test_acch_equals_reference_on_blocky_labels():
    # large uniform regions take the kernel's uniform-window shortcut
    rng = np.random.default_rng(3)
    labels = np.kron(rng.integers(0, 20, (6, 6)), np.ones((11, 11))).astype(np.uint8)
    mask = np.ones(labels.shape, bool)
    mask[20:40, 5:50] = False
    for m in (None, mask):
        np.testing.assert_array_equal(acch(labels, mask=m), acch_reference(labels, mask=m))


def test_acch_length_and_normalisation():
    labels = np.random.default_rng(0).integers(0, 20, (200, 200)).astype(np.uint8)
    hist = acch(labels)
    assert hist.shape == (2100,)
    assert abs(float(hist.sum()) - 1.0) < 1e-5
    assert (hist >= 0).all()


def test_no_pair_gives_zeros():
    assert not acch(np.zeros((1, 1), np.uint8)).any()
    assert not acch(np.zeros((5, 5), np.uint8), mask=np.zeros((5, 5), bool)).any()


def test_pair_index_is_upper_triangular_row_major():
    n = 20
    seen = [pair_index(i, j, n) for i in range(n) for j in range(i, n)]
    assert seen == list(range(n * (n + 1) // 2))
    assert pair_index(5, 2, n) == pair_index(2, 5, n)
    assert all(pair_colors(pair_index(i, j, n), n) == (i, j) for i in range(n) for j in range(i, n))


def test_quarter_turn_shifts_angle_bins_by_five():
    rng = np.random.default_rng(7)
    labels = rng.integers(0, 20, (60, 60)).astype(np.uint8)
    before = acch(labels).reshape(-1, 10)
    after = acch(np.rot90(labels)).reshape(-1, 10)
    for b in range(10):
        np.testing.assert_array_equal(after[:, (b + 5) % 10], before[:, b])


def test_half_turn_leaves_acch_unchanged():
    # the ACCH cannot tell a view from the same view turned by 180 deg
    rng = np.random.default_rng(8)
    labels = rng.integers(0, 20, (47, 47)).astype(np.uint8)
    np.testing.assert_array_equal(acch(np.rot90(labels, 2)), acch(labels))


@pytest.mark.parametrize("bad,error", [
    (np.zeros((5, 5), np.float32), TypeError),
    (np.zeros((5, 5, 1), np.uint8), ValueError),
    (np.zeros(5, np.uint8), ValueError),
    (np.full((5, 5), 20, np.uint8), ValueError),
    (np.full((5, 5), -1, np.int16), ValueError),
    ([[0, 1], [1, 0]], TypeError),
])
def test_bad_labels_get_clear_errors(bad, error):
    with pytest.raises(error) as info:
        acch(bad)
    assert len(str(info.value).splitlines()) == 1


@pytest.mark.parametrize("radius", [0.5, 0, -3, float("nan"), float("inf")])
def test_radius_below_one_is_refused(radius):
    with pytest.raises(ValueError, match="radius"):
        acch(np.zeros((5, 5), np.uint8), radius=radius)


def test_mask_must_match():
    with pytest.raises(ValueError, match="mask"):
        acch(np.zeros((5, 5), np.uint8), mask=np.ones((4, 5), bool))


def test_normalize_colors_shape_and_errors():
    out = normalize_colors(np.zeros((3, 4, 3), np.uint8))
    assert out.dtype == np.float32 and out.shape == (3, 4, 3) and np.isfinite(out).all()
    with pytest.raises(TypeError):
        normalize_colors(np.zeros((3, 4, 3), np.float32))
    with pytest.raises(ValueError):
        normalize_colors(np.zeros((3, 4), np.uint8))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_brightness_scaling_keeps_labels(seed):
    rgb = synthetic_rgb(seed)
    palette = Palette.fit([rgb], n_colors=20, seed=0)
    dimmed = np.clip(np.round(rgb.astype(np.float32) * 0.6), 0, 255).astype(np.uint8)
    changed = np.mean(palette.labels(rgb) != palette.labels(dimmed))
    assert changed <= 0.05, f"{changed:.1%} of labels changed under 0.6x brightness"


def test_palette_fit_is_deterministic_and_round_trips(tmp_path):
    rgb = synthetic_rgb(1)
    a = Palette.fit([rgb], n_colors=20, seed=0)
    b = Palette.fit([rgb], n_colors=20, seed=0)
    np.testing.assert_array_equal(a.centres, b.centres)
    labels = a.labels(rgb)
    assert labels.dtype == np.uint8 and labels.shape == rgb.shape[:2] and labels.max() < 20
    path = a.save(tmp_path / "palette.npz")
    loaded = Palette.load(path)
    np.testing.assert_array_equal(loaded.centres, a.centres)
    assert loaded.digest == a.digest
    np.testing.assert_array_equal(loaded.labels(rgb), labels)


def test_palette_labels_are_nearest_centre():
    rgb = synthetic_rgb(2, size=40)
    palette = Palette.fit([rgb], n_colors=8, seed=1)
    feats = normalize_colors(rgb).reshape(-1, 1, 3)
    brute = np.argmin(((feats - palette.centres[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(palette.labels(rgb).ravel(), brute)


def test_palette_load_refuses_damaged_files(tmp_path):
    with pytest.raises(PaletteError, match="does not exist"):
        Palette.load(tmp_path / "missing.npz")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a palette")
    with pytest.raises(PaletteError, match="not a readable palette"):
        Palette.load(broken)


def test_distances_and_nearest():
    rng = np.random.default_rng(4)
    protos = rng.random((30, 2100)).astype(np.float32)
    protos /= protos.sum(1, keepdims=True)
    queries = protos[[3, 17, 3]] + rng.normal(0, 1e-6, (3, 2100)).astype(np.float32)
    a, b = protos[0], protos[1]
    assert l1(a, a) == 0 and intersection(a, a) == pytest.approx(0, abs=1e-6) and chi2(a, a) == 0
    assert l1(a, b) == pytest.approx(np.abs(a - b).sum(), rel=1e-5)
    assert l1(a, b) == pytest.approx(2 * intersection(a, b), rel=1e-4)
    assert chi2(a, b) == pytest.approx(0.5 * ((a - b) ** 2 / (a + b)).sum(), rel=1e-5)
    for metric in ("l1", "intersection", "chi2"):
        index, dist = nearest(queries, protos, metric)
        assert index.tolist() == [3, 17, 3]
        full = pairwise(queries, protos, metric)
        np.testing.assert_allclose(dist, full.min(1), rtol=1e-6)
    with pytest.raises(ValueError, match="unknown ACCH metric"):
        nearest(queries, protos, "cosine")
    with pytest.raises(ValueError, match="at least one prototype"):
        nearest(queries, protos[:0])
    with pytest.raises(ValueError, match="bins"):
        nearest(queries[:, :100], protos)


def test_cli_prints_summary(tmp_path):
    path = tmp_path / "scene.png"
    cv2.imwrite(str(path), synthetic_rgb(5)[..., ::-1])
    out = subprocess.run([sys.executable, "-m", "services.cli", "acch", str(path)],
                         capture_output=True, text=True, check=True).stdout
    assert "2100 bins" in out and "non-zero" in out
    assert out.count("colours ") >= 5  # the five top pairs


def test_cli_bad_image_is_one_sentence(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "acch", str(tmp_path / "nope.png")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr and "Traceback" not in proc.stderr


def _turned_acchs(img: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """The 36-bin ACCHs (8 colours, radius 12) of ``img`` turned by ``angle`` and of ``img``,
    each cut to the 200-px disk about its centre."""
    turned = cv2.warpAffine(img, cv2.getRotationMatrix2D((199.5, 199.5), angle, 1.0), (400, 400),
                            flags=cv2.INTER_NEAREST)
    palette = Palette.fit([img], n_colors=8, seed=0)
    mask = disk_mask(200)
    crop = lambda im: palette.labels(np.ascontiguousarray(im[100:300, 100:300]))
    return tuple(acch(crop(im), 8, 36, 12.0, mask) for im in (turned, img))


@pytest.mark.parametrize("angle", [0.0, 1.0, 2.0, 4.0, 7.5, -3.0, 30.0])
def test_rotation_is_read_from_the_harmonics(angle):
    from services.acch import rotation_deg

    rng = np.random.default_rng(4)
    img = np.zeros((400, 400, 3), np.uint8)   # a large textured rectangle, cut to a disk later
    for _ in range(40):
        x, y = rng.integers(80, 320, 2)
        cv2.rectangle(img, (int(x), int(y)), (int(x) + 30, int(y) + 18), tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
    a, b = _turned_acchs(img, angle)
    # cv2 turns counter-clockwise for positive angles; the sign follows the image convention.
    # Precise near zero (what the goal check needs); content entering the disk biases large angles.
    tolerance = 0.5 if abs(angle) <= 10 else 0.12 * abs(angle)
    assert abs(abs(rotation_deg(a, b, 8, 36)) - abs(angle)) < tolerance
    assert abs(rotation_deg(b, b, 8, 36)) < 1e-9


@pytest.mark.parametrize("angle", [2.0, -3.0, 92.0, -87.0])
def test_a_view_that_repeats_every_quarter_turn_is_read_modulo_it(angle):
    """A pattern with four-fold symmetry (a square top) carries no first harmonic: read modulo 90
    from the second, a 2-deg turn reads 2 whether or not a quarter turn is added."""
    from services.acch import rotation_deg

    rng = np.random.default_rng(5)
    img = np.zeros((400, 400, 3), np.uint8)
    for _ in range(12):
        x, y = rng.integers(110, 190, 2)
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        for quarter in range(4):            # the same patch turned by every quarter turn about the centre
            pts = np.array([[x, y], [x + 26, y], [x + 26, y + 14], [x, y + 14]], np.float64) - 199.5
            c, s = np.cos(quarter * np.pi / 2), np.sin(quarter * np.pi / 2)
            turned_pts = pts @ np.array([[c, s], [-s, c]]) + 199.5
            cv2.fillPoly(img, [np.rint(turned_pts).astype(np.int32)], colour)
    a, b = _turned_acchs(img, angle)
    expected = (angle + 45.0) % 90.0 - 45.0
    read = rotation_deg(a, b, 8, 36, period=90.0)
    assert -45.0 < read <= 45.0 and abs(abs(read) - abs(expected)) < 1.0, read   # 36 bins: the second harmonic alone


def test_the_goal_checks_fine_acch_counted_per_angle_bin_is_the_definitions():
    """Many offsets (radius 12, 36 bins: 220 offsets) are counted per angle bin, a few per offset;
    both are the plain definition's ACCH, with and without a mask, also where the bins are as
    many as the offsets."""
    from services.acch.histogram import _slots, half_offsets
    rng = np.random.default_rng(5)
    labels = np.repeat(np.repeat(rng.integers(0, 20, (6, 6)), 4, axis=0), 4, axis=1).astype(np.uint8)
    labels[rng.random(labels.shape) < 0.1] = 19
    mask = disk_mask(24)
    for radius, bins in ((12.0, 36), (12.0, 220), (4.2, 10)):
        dys, _, angle_bins = half_offsets(radius, bins)
        slots, _ = _slots(len(dys), angle_bins, bins, 21)
        assert (len(set(slots.tolist())) < len(dys)) == (radius == 12.0)
        assert (slots == np.arange(len(dys))).all() == (radius == 4.2)
        for m in (None, mask):
            assert np.allclose(acch(labels, 20, bins, radius, m), acch_reference(labels, 20, bins, radius, m), atol=1e-7)
