"""tools/train_colour.py: gradient descent through the segmentation lowers the loss and restores detection."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from train_colour import train  # noqa: E402


def test_training_lowers_the_loss_and_restores_detection():
    r = train(steps=40, frames=2, echo=lambda *_: None)
    print(f"loss {r['first']:.5f} -> {r['final']:.5f}, found {r['found_before']} -> {r['found_after']}")
    assert r["final"] < 0.25 * r["first"] and r["final"] < 0.001
    assert r["found_after"] == r["disks"] > r["found_before"]
