"""tune/report.py: the best candidate's summary, flagged when every candidate fell."""
import json

from tune import config as C
from tune import report as RE


def _row(loss, fell, finite=True):
    cfg = C.resolve(C.merge(C.library_defaults(), {}))
    row = {"iteration": 0, "start": 0, "loss": loss, "force_rms": 5.0, "force_peak": 9.0, "balance_rms": 0.01,
           "v_ratio": 0.3, "fell": fell, "rollouts": 4, "finite": finite}
    row.update({n: (lo * hi) ** 0.5 for n, (lo, hi) in cfg["bounds"].items()})
    return cfg, row


def test_a_fallen_best_is_flagged_in_best_params(tmp_path):
    cfg, standing = _row(3.0, 0.0)
    _, fallen = _row(11.0, 1.0)
    assert RE.best_row([fallen, standing]) is standing  # a standing candidate wins over a lower fallen one
    assert RE.fallen_warning(standing) is None
    assert "warning" not in RE.write_best(tmp_path, cfg, standing)
    summary = RE.write_best(tmp_path, cfg, RE.best_row([fallen]))  # every candidate fell
    assert summary["warning"].startswith("WARNING: every candidate fell")
    assert json.loads((tmp_path / RE.BEST).read_text())["warning"] == summary["warning"]
    _, nan = _row(float("nan"), 0.0, finite=False)
    assert "no finite loss" in RE.fallen_warning(nan)
