"""The view's smoothing is OpenCV's 8-bit Gaussian blur, bit for bit (services/acch/smoothing.py)."""

import cv2
import numpy as np
import pytest

from services.acch.smoothing import gaussian_blur, taps


@pytest.mark.parametrize("sigma", [0.3, 0.5, 0.8, 1.0, 1.5, 2.0, 2.7, 3.3, 5.0])
@pytest.mark.parametrize("shape", [(200, 200, 3), (31, 17, 3), (40, 23), (25, 26, 4), (12, 50, 1)])
def test_the_blur_is_opencvs_to_the_bit(sigma, shape):
    rng = np.random.default_rng(int(sigma * 10) + len(shape))
    noisy = (rng.random(shape) * 256).astype(np.uint8)
    smooth = cv2.GaussianBlur(noisy, (0, 0), 3).reshape(shape)     # flat faces and edges, as a render
    for image in (noisy, smooth, np.full(shape, 255, np.uint8), np.zeros(shape, np.uint8)):
        expected = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT).reshape(shape)
        got = gaussian_blur(image, sigma)
        assert got.shape == image.shape and got.dtype == np.uint8
        assert np.array_equal(got, expected)


def test_the_taps_sum_to_one_in_eight_fraction_bits():
    for sigma in (0.3, 1.5, 5.0):
        k = taps(sigma)
        assert k.sum() == 256 and len(k) == int(round(6 * sigma + 1)) | 1
        assert np.array_equal(k, k[::-1])


def test_what_it_does_not_compile_is_opencvs():
    image = np.random.default_rng(0).random((200, 200, 3)).astype(np.float32)
    assert np.array_equal(gaussian_blur(image, 1.5), cv2.GaussianBlur(image, (0, 0), 1.5, borderType=cv2.BORDER_REFLECT))
    tiny = np.arange(27, dtype=np.uint8).reshape(3, 3, 3)      # smaller than the kernel
    assert np.array_equal(gaussian_blur(tiny, 1.5), cv2.GaussianBlur(tiny, (0, 0), 1.5, borderType=cv2.BORDER_REFLECT))
