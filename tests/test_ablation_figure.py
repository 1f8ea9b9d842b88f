"""The ablation figure: a panel per phantom, the data ablations apart, no colour shared by two
series of a panel (issue 24, item 5)."""

import matplotlib
import pandas as pd
import pytest

matplotlib.use("Agg")


def _table():
    rows = [("X", "study", 500), ("X", "study (200)", 200), ("X", "oracle", 500),
            ("X", "start-ipro", 200), ("Y", "study", 500), ("Y", "oracle", 500),
            ("X-m0.5", "study", 200), ("X-objective-sum", "study", 200)]
    return pd.DataFrame([{"phantom": p, "variant": v, "scenarios": n,
                          "d98_iqr_rel_ipro": 0.1 * (i + 1), "d98_p5_minus_ipro": 0.2 * i - 0.5}
                         for i, (p, v, n) in enumerate(rows)])


def _bar_colours(ax):
    """Face colour and label of every bar series (one barh container each) in the axes."""
    return [(tuple(c.patches[0].get_facecolor()[:3]), c.get_label()) for c in ax.containers]


def test_one_panel_per_phantom_and_the_data_ablations_apart():
    from ipao.report.ablations import figure_groups

    groups = figure_groups(_table())
    assert [t for t, _ in groups] == ["X", "Y", "X: spot data and plans varied"]
    data = groups[2][1]
    # the reference is the phantom's study row on the data ablations' scenario count
    assert list(data["label"]) == ["X study (200)", "X-m0.5", "X-objective-sum"]


def test_no_two_series_of_a_panel_share_a_colour():
    import matplotlib.pyplot as plt

    from ipao.report.ablations import ablation_axes

    fig, panels = ablation_axes(_table())
    try:
        assert len(panels) == 3
        expected = [4, 2, 3]
        for (title, axes), n in zip(panels, expected, strict=True):
            for ax in axes:
                series = _bar_colours(ax)
                assert len(series) == n, title
                colours = [c for c, _ in series]
                assert len(set(colours)) == len(colours), f"{title}: a colour is used twice {series}"
        # a variant keeps its colour from phantom to phantom
        x = dict((lab, c) for c, lab in _bar_colours(panels[0][1][0]))
        y = dict((lab, c) for c, lab in _bar_colours(panels[1][1][0]))
        assert x["oracle"] == y["oracle"] and x["study"] == y["study"]
    finally:
        plt.close(fig)


@pytest.mark.parametrize("n", [3, 17, 25])
def test_series_colours_are_distinct_for_any_count(n):
    from ipao.report.ablations import series_colours

    cols = series_colours([f"s{i}" for i in range(n)])
    assert len(set(cols.values())) == n
