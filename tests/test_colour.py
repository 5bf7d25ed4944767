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


def _patches():
    # red ink, blue ink, white paper, grey bed, black, under three light levels
    base = torch.tensor([[0.80, 0.10, 0.09], [0.08, 0.18, 0.72], [0.93, 0.93, 0.91], [0.45, 0.45, 0.46],
                         [0.02, 0.01, 0.02]])
    gains = torch.tensor([0.5, 1.0, 1.2])
    px = (base[None] * gains[:, None, None]).clamp(0, 1)  # (3 gains, 5 patches, 3)
    return px.permute(2, 0, 1)[None]  # (1, 3, 3, 5)


def test_colour_evidence_separates_inks_under_any_light():
    from e2h_torch.colour import colour_evidence

    x = _patches()
    red = colour_evidence(x, "red")[0, 0]
    blue = colour_evidence(x, "blue")[0, 0]
    assert (red[:, 0] > 0.95).all() and (blue[:, 1] > 0.95).all()
    assert (red[:, 1:] < 0.05).all() and (blue[:, [0, 2, 3, 4]] < 0.05).all()


def test_chromaticity_is_gain_invariant():
    from e2h_torch.colour import chromaticity

    x = torch.rand(2, 3, 5, 5, dtype=torch.float64) * 0.5 + 0.2
    c1, v1 = chromaticity(x)
    c2, v2 = chromaticity(x * 1.7)
    assert torch.allclose(c1, c2, atol=2e-3) and torch.allclose(v2, v1 * 1.7)


def test_colour_evidence_gradients_reach_input_and_parameters():
    from e2h_torch.colour import colour_evidence

    x = _patches().double().requires_grad_()
    t = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: colour_evidence(a, "red", threshold=b, softness=0.2), (x, t))


@pytest.mark.parametrize("kwargs, exc, match", [({"colour": "green"}, ValueError, "colour"),
                                                ({"colour": "red", "softness": 0.0}, ValueError, "softness"),
                                                ({"colour": "red", "min_brightness": -1.0}, ValueError, "min_brightness")])
def test_colour_evidence_bad_arguments(kwargs, exc, match):
    from e2h_torch.colour import colour_evidence

    with pytest.raises(exc, match=match):
        colour_evidence(torch.zeros(1, 3, 4, 4), **kwargs)
    with pytest.raises(ValueError, match="input"):
        colour_evidence(torch.zeros(1, 1, 4, 4), "red")


def test_uint8_evidence_equals_float_evidence_and_reference():
    """The integer uint8 path, the float path and the chromaticity definition agree."""
    from e2h_torch.colour import chromaticity, colour_evidence

    x8 = torch.randint(0, 256, (2, 3, 9, 11), dtype=torch.uint8, generator=torch.Generator().manual_seed(3))
    xf = x8.double() / 255
    chroma, v = chromaticity(xf)
    for colour, own, others in (("red", 0, (1, 2)), ("blue", 2, (0, 1))):
        d = chroma[:, own : own + 1] - torch.maximum(chroma[:, others[0] : others[0] + 1], chroma[:, others[1] : others[1] + 1])
        ref = torch.sigmoid((d - 0.2) / 0.04) * torch.sigmoid((v - 0.06) / 0.015)
        assert torch.allclose(colour_evidence(xf, colour), ref, atol=1e-12)
        out8 = colour_evidence(x8, colour)
        assert out8.dtype == torch.float32 and torch.allclose(out8.double(), ref, atol=1e-5)


def test_cpu_sub_batches_give_the_same_evidence(monkeypatch):
    import e2h_torch.colour as colour

    x = torch.randint(0, 256, (5, 3, 12, 16), dtype=torch.uint8, generator=torch.Generator().manual_seed(4))
    whole = colour.evidence_maps(x, ("red", "blue"), (0.2, 0.25), (0.04, 0.05), 0.06)
    monkeypatch.setattr(colour, "_CPU_CHUNK_PIXELS", 2 * 12 * 16)  # sub-batches of 2, 2 and 1 frames
    split = colour.evidence_maps(x, ("red", "blue"), (0.2, 0.25), (0.04, 0.05), 0.06)
    assert split.shape == (5, 2, 12, 16) and torch.equal(whole, split)


def test_uint8_table_equals_the_per_pixel_evidence():
    """CPU inference on uint8 reads a table computed by the same operations: the float32 values of the per-pixel
    computation (the path taken when a threshold requires grad), for every (excess, sum) pair, to the bit but for
    torch's sigmoid, whose vectorised loop and scalar tail may round one ulp apart."""
    import e2h_torch.colour as colour

    every = torch.stack(torch.meshgrid(torch.arange(256), torch.arange(256), indexing="ij"), 0)  # all (R, G) pairs
    images = [torch.cat([every, b * torch.ones_like(every[:1])], 0)[None].to(torch.uint8) for b in (0, 37, 128, 255)]
    images.append(torch.randint(0, 256, (3, 3, 29, 31), dtype=torch.uint8, generator=torch.Generator().manual_seed(7)))
    thresholds = [torch.tensor(0.2), torch.tensor(0.3)]
    softnesses = [torch.tensor(0.04), torch.tensor(0.05)]
    trainable = [t.clone().requires_grad_() for t in thresholds]
    for x in images:
        table = colour.evidence_maps(x, ("red", "blue"), thresholds, softnesses, 0.06)
        direct = colour.evidence_maps(x, ("red", "blue"), trainable, softnesses, 0.06)
        assert direct.requires_grad and not table.requires_grad
        assert torch.allclose(table, direct.detach(), rtol=1.2e-7, atol=0.0)  # one float32 ulp
        assert (table == direct.detach()).float().mean() > 0.99
    direct.sum().backward()  # the per-pixel path keeps the parameters' gradients
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in trainable)


def test_uint8_tables_are_cached_per_parameters_and_bounded():
    import e2h_torch.colour as colour

    x = torch.randint(0, 256, (1, 3, 8, 8), dtype=torch.uint8, generator=torch.Generator().manual_seed(8))
    colour._TABLES.clear()
    first = colour.evidence_maps(x, ("red",), (0.2,), (0.04,), 0.06)
    assert len(colour._TABLES) == 1
    assert torch.equal(colour.evidence_maps(x, ("red",), (0.2,), (0.04,), 0.06), first) and len(colour._TABLES) == 1
    for i in range(2 * colour._MAX_TABLES):
        other = colour.evidence_maps(x, ("red",), (0.5 + 0.01 * i,), (0.04,), 0.06)
        assert not torch.equal(other, first)
    assert len(colour._TABLES) == colour._MAX_TABLES
