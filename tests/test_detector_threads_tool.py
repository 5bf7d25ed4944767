"""tools/detector_threads.py: every rule is timed, and the detector's thread constants come back afterwards."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import detector_threads  # noqa: E402  (a tool, not a package module)

import e2h_torch.fiducial as fid  # noqa: E402
from e2h_torch import _backends  # noqa: E402


def test_each_rule_is_timed_and_the_constants_come_back(monkeypatch):
    before = (_backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD)
    seen = []
    real = fid.FiducialDetector.forward

    def spy(self, frames):
        seen.append((_backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD))
        return real(self, frames)

    monkeypatch.setattr(fid.FiducialDetector, "forward", spy)
    out = detector_threads.time_rules(2, (240, 320), repeat=2, calls=1)
    rules = detector_threads.rules()
    assert list(out) == list(rules)
    assert all(len(v) == 2 and all(t > 0 for t in v) for v in out.values())
    assert set(seen) == set(rules.values())  # each rule's constants were in force during its calls
    assert (_backends.TORCH_PIXELS_PER_THREAD, _backends.IMAGE_PIXELS_PER_THREAD) == before
