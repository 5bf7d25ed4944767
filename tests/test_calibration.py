import pytest
import torch

from e2h_torch.calibration import DEFAULT_UM_PER_PX, Calibration


def test_default_camera():
    assert DEFAULT_UM_PER_PX == 281.25
    c = Calibration()
    assert c.to_mm(1280.0) == pytest.approx(360.0)
    assert Calibration.from_field_of_view(360, 1280) == c


def test_from_target_and_round_trip():
    c = Calibration.from_target(50.0, 200.0)
    assert c.um_per_px == 250.0
    x = torch.tensor([1.5, -2.0], dtype=torch.float64)
    assert torch.allclose(c.to_px(c.to_mm(x)), x)
    assert c.to_mm(x).dtype == torch.float64


@pytest.mark.parametrize("kwargs, name", [({"um_per_px": 0}, "um_per_px"), ({"um_per_px": -1.0}, "um_per_px"),
                                          ({"um_per_px": float("nan")}, "um_per_px")])
def test_bad(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Calibration(**kwargs)
    with pytest.raises(ValueError, match="distance_px"):
        Calibration.from_target(10.0, 0.0)
    with pytest.raises(TypeError, match="width_px"):
        Calibration.from_field_of_view(360.0, "1280")
