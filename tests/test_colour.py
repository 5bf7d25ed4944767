import cv2
import numpy as np
import pytest
import torch

from e2h_torch import rgb_to_grey


def test_matches_opencv_rgb2gray():
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 256, (2, 3, 9, 11), generator=g, dtype=torch.uint8)
    grey = rgb_to_grey(x)
    assert grey.shape == (2, 1, 9, 11) and grey.dtype == torch.float32
    for b in range(2):
        ref = cv2.cvtColor(x[b].permute(1, 2, 0).numpy(), cv2.COLOR_RGB2GRAY).astype(np.float64)
        # OpenCV rounds to uint8 (fixed point); ours is exact float.
        np.testing.assert_allclose(grey[b, 0].double().numpy() * 255, ref, atol=0.51)


def test_grey_passthrough_and_float_dtype():
    x = torch.rand(1, 1, 4, 4, dtype=torch.float64)
    assert torch.equal(rgb_to_grey(x), x)
    y = torch.rand(1, 3, 4, 4, dtype=torch.float64, requires_grad=True)
    out = rgb_to_grey(y)
    assert out.dtype == torch.float64
    out.sum().backward()
    assert torch.allclose(y.grad.sum(dim=(0, 2, 3)), torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64) * 16)


@pytest.mark.parametrize("bad, exc", [(torch.zeros(1, 2, 4, 4), ValueError), (torch.zeros(3, 4, 4), ValueError),
                                      (torch.zeros(1, 3, 4, 4, dtype=torch.int64), TypeError)])
def test_bad_input(bad, exc):
    with pytest.raises(exc, match="input"):
        rgb_to_grey(bad)
