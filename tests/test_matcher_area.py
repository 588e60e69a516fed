"""area_downscale (the network input's resize) against cv2.INTER_AREA, bit for bit."""

import cv2
import numpy as np
import pytest

from fgam.attention import preprocess
from fgam.errors import InvalidImage
from fgam.matcher import area_downscale, available_paths


def _reference(img: np.ndarray, fy: int, fx: int) -> np.ndarray:
    h, w = img.shape[0] // fy, img.shape[1] // fx
    x = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    x *= 1.0 / 255.0
    return x


def _images(rng: np.random.Generator, shape: tuple[int, int]) -> list[np.ndarray]:
    """Noise, few levels (many ties in the rounding) and black-or-white pixels."""
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    return [
        noise,
        (noise // 64 * 64).astype(np.uint8),
        np.where(noise < 128, 0, 255).astype(np.uint8),
    ]


@pytest.mark.parametrize("path", available_paths())
@pytest.mark.parametrize(
    "fy, fx", [(1, 2), (2, 1), (1, 3), (3, 3), (4, 4), (2, 4), (4, 2), (3, 5), (5, 5), (8, 6)]
)
def test_area_downscale_is_cv2_inter_area_over_255(fy, fx, path):
    rng = np.random.default_rng(fy * 10 + fx)
    for ho, wo in [(7, 13), (1, 1), (33, 40)]:
        for img in _images(rng, (ho * fy, wo * fx)):
            got = area_downscale(img, fy, fx, path=path)
            assert got.dtype == np.float32 and got.shape == (ho, wo)
            np.testing.assert_array_equal(
                got.view(np.uint32), _reference(img, fy, fx).view(np.uint32)
            )


def test_area_downscale_reads_any_strides():
    img = np.random.default_rng(1).integers(0, 256, (64, 96), dtype=np.uint8)
    view = img[::-1, ::2]
    np.testing.assert_array_equal(
        area_downscale(view, 4, 4), _reference(np.ascontiguousarray(view), 4, 4)
    )


def test_area_downscale_refuses_what_it_cannot_reproduce():
    img = np.zeros((8, 8), np.uint8)
    with pytest.raises(ValueError, match="not supported"):
        area_downscale(img, 2, 2)  # OpenCV rounds its 2 x 2 case half up
    with pytest.raises(ValueError, match="not supported"):
        area_downscale(np.zeros((300, 1), np.uint8), 258, 1)
    with pytest.raises(ValueError, match="multiples"):
        area_downscale(img, 3, 1)
    with pytest.raises(ValueError, match="fx must be"):
        area_downscale(img, 1, 0)
    with pytest.raises(InvalidImage):
        area_downscale(img.astype(np.float32), 4, 4)
    # the kernel's own check: factors whose product overflows 32 bits are not let through
    from fgam import _matcher

    for path in available_paths():
        with pytest.raises(ValueError, match="fy \\* fx <="):
            _matcher.area_downscale(img, 46341, 46341, path)


@pytest.mark.parametrize("shape", [(1024, 1280), (512, 640), (768, 960), (1000, 1250), (256, 320)])
def test_preprocess_matches_the_cv2_resize(shape):
    img = np.random.default_rng(2).integers(0, 256, shape, dtype=np.uint8)
    x = preprocess(img, (256, 320))
    ref = img if shape == (256, 320) else cv2.resize(img, (320, 256), interpolation=cv2.INTER_AREA)
    ref = ref.astype(np.float32)
    ref *= 1.0 / 255.0
    assert x.shape == (1, 1, 256, 320) and x.dtype == np.float32
    np.testing.assert_array_equal(x[0, 0].view(np.uint32), ref.view(np.uint32))
