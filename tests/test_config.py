from pathlib import Path

import pytest
import yaml

from e2h_torch.config import DEFAULTS, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_repository_default_yaml_mirrors_defaults():
    assert yaml.safe_load((ROOT / "configs" / "default.yaml").read_text()) == DEFAULTS


def test_load_config_overrides_subset(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("edges:\n  sigma: 2.5\n")
    cfg = load_config(f)
    assert cfg["edges"]["sigma"] == 2.5
    assert cfg["edges"]["low_threshold"] == DEFAULTS["edges"]["low_threshold"]
    assert DEFAULTS["edges"]["sigma"] == 1.0, "defaults must not be modified"


@pytest.mark.parametrize("text, match", [("edges:\n  sigmaa: 1\n", "sigmaa"), ("- 1\n", "mapping"),
                                         ("edges: [1, 2\n", "YAML"), ("filter: 3\n", "filter")])
def test_bad_config(tmp_path, text, match):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_config(f)


def test_missing_config(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


@pytest.mark.parametrize("text, match", [("fiducial:\n  downsample: 2.5\n", "downsample"),
                                         ("fiducial:\n  coarse_to_fine: 1\n", "coarse_to_fine"),
                                         ("fiducial:\n  radius_range: [1, 2, 3]\n", "radius_range"),
                                         ("video:\n  backend: 3\n", "backend"),
                                         ("calibration:\n  target_distance_mm: abc\n", "target_distance_mm")])
def test_wrong_types(tmp_path, text, match):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_config(f)


def test_detector_from_config():
    from e2h_torch.fiducial import FiducialDetector

    det = FiducialDetector.from_config(load_config(overrides={"fiducial": {"radius_range": [10, 20]}}))
    assert det.radius_range == (10.0, 20.0) and det.kernel_size == 5
