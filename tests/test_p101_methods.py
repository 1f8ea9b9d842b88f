"""Each method wins at its own game on P101 (the real phantom, study budget).

Generates P101 and optimizes all three plans (about 3 minutes on 2 cores): the slowest test of
the suite, and the one that says the optimizers do what their names promise on real spot data.
"""

import numpy as np
import pytest

from ipao.core.config import load_experiment_config
from ipao.core.store import read_plan
from ipao.dose.generate import generate_phantom
from ipao.optimize.run import optimize_file


@pytest.mark.slow
def test_each_method_wins_at_its_own_game_on_p101(tmp_path):
    cfg = load_experiment_config()
    path, report = generate_phantom("P101", tmp_path, progress=False)
    assert all(m.ok for m in report.matches)
    summary = optimize_file(path, "all", "study", cfg, progress=False)
    stored = {m: read_plan(path, m, report.n_spots) for m in ("4dro", "ipo", "ipro")}
    g = stored["4dro"].spot_index  # the filtered 4DRO plan's spots, shared by IPO and IPRO
    for p in stored.values():
        np.testing.assert_array_equal(p.spot_index, g)
        w = p.weights[g]
        assert np.all(np.isfinite(w)) and w.min() >= cfg.min_spot_weight_mu
    # compared on the plan's spot set (removed spots are neither delivered nor timed): the
    # comparison optimize_file makes of the weights it stored, not made again from the file
    assert summary["spots"]["plan"] == g.size
    c = summary["comparison"]
    assert set(c) == {"4dro", "ipo", "ipro"}
    assert c["ipo"]["nominal"] < c["4dro"]["nominal"]
    assert c["ipo"]["nominal"] < c["ipro"]["nominal"]
    assert c["ipro"]["ipro_worst"] < c["ipo"]["ipro_worst"]
    assert c["4dro"]["worst_phase"] < c["ipo"]["worst_phase"]
