"""The ablation figure: a panel per phantom, the data ablations apart, colour by the axis of the
study a row varies (issue 24, item 5; issue 32, item 4)."""

import dataclasses

import matplotlib
import pandas as pd
import pytest
from matplotlib.colors import to_rgb

matplotlib.use("Agg")


def _table():
    rows = [("X", "study", 500), ("X", "study (200)", 200), ("X", "oracle-horizon-field", 200),
            ("X", "start-ipro", 200), ("X", "oracle", 500), ("X", "horizon-two-layers", 200),
            ("X", "not-a-variant", 200), ("Y", "study", 500), ("Y", "oracle", 500),
            ("Y", "adaptive-period", 500), ("X-m0.5", "study", 200),
            ("X-objective-sum", "study", 200)]
    return pd.DataFrame([{"phantom": p, "variant": v, "scenarios": n,
                          "d98_iqr_rel_ipro": 0.1 * (i + 1), "d98_p5_minus_ipro": 0.2 * i - 0.5}
                         for i, (p, v, n) in enumerate(rows)])


def _bars(ax):
    """``(series label, axis, face colour, hatch)`` of every bar rectangle in the axes."""
    return [(c.get_label(), p.get_gid(), to_rgb(p.get_facecolor()), p.get_hatch())
            for c in ax.containers for p in c.patches]


@pytest.fixture
def figure():
    import matplotlib.pyplot as plt

    from ipao.report.ablations import ablation_axes

    fig, panels = ablation_axes(_table())
    yield fig, panels
    plt.close(fig)


def test_one_panel_per_phantom_and_the_data_ablations_apart():
    from ipao.report.ablations import figure_groups

    groups = figure_groups(_table())
    assert [t for t, _ in groups] == ["X", "Y", "X: spot data and plans varied"]
    data = groups[2][1]
    # the reference is the phantom's study row on the data ablations' scenario count
    assert list(data["label"]) == ["X study (200)", "X-m0.5", "X-objective-sum"]
    assert list(data["axes"]) == [("study",), ("data",), ("data",)]


def test_rows_are_grouped_by_axis_the_two_axis_rows_last():
    from ipao.report.ablations import figure_groups

    x = figure_groups(_table())[0][1]
    assert list(x["label"]) == ["study", "study (200)", "oracle", "horizon-two-layers",
                                "start-ipro", "not-a-variant", "oracle-horizon-field"]
    assert list(x["axes"]) == [("study",), ("study",), ("predictor",), ("horizon",),
                               ("start plan",), ("other",), ("predictor", "horizon")]
    assert set(x["full"]) == {500}


def test_every_bar_has_its_axis_colour_one_colour_per_axis(figure):
    from ipao.report.methods import AXIS_COLORS, COLORS

    _, panels = figure
    seen = {}
    for title, axes in panels:
        for ax in axes:
            for label, axis, colour, _ in _bars(ax):
                assert colour == to_rgb(AXIS_COLORS[axis]), (title, label, axis)
                seen.setdefault(axis, set()).add(colour)
    assert set(seen) == {"study", "predictor", "horizon", "start plan", "data", "other"}
    assert all(len(c) == 1 for c in seen.values())
    # different axes, different colours
    assert len({next(iter(c)) for c in seen.values()}) == len(seen)
    # the study's configuration has IPAO's colour of the method figures
    assert seen["study"] == {to_rgb(COLORS["ipao"])}


def test_a_row_varying_two_axes_shows_both_colours(figure):
    _, panels = figure
    bars = _bars(panels[0][1][0])
    both = [(axis, colour) for label, axis, colour, _ in bars if label == "oracle-horizon-field"]
    assert [a for a, _ in both] == ["predictor", "horizon"]
    assert both[0][1] != both[1][1]
    # every other row is one bar
    assert all(sum(lab == label for lab, *_ in bars) == 1
               for label, *_ in bars if label != "oracle-horizon-field")


def test_the_study_rows_are_marked(figure):
    _, panels = figure
    for title, axes in panels:
        ticks = axes[0].get_yticklabels()
        assert ticks, title
        for t in ticks:
            study = t.get_text().split(" (")[0].removeprefix("X ") == "study"
            assert (t.get_fontweight() == "bold") == study, (title, t.get_text())
    x_ticks = [t.get_text() for t in panels[0][1][0].get_yticklabels()]
    assert x_ticks[:2] == ["study (500)", "study (200)"]


def test_rows_on_fewer_scenarios_than_the_study_are_hatched(figure):
    from ipao.report.ablations import FEW_HATCH

    _, panels = figure
    x = {label: hatch for label, _, _, hatch in _bars(panels[0][1][0])}
    assert x["study"] is None and x["oracle"] is None          # 500, the study's count
    assert x["study (200)"] == FEW_HATCH and x["start-ipro"] == FEW_HATCH
    assert x["oracle-horizon-field"] == FEW_HATCH
    # the data ablations' panel: all on 200 of the phantom's 500
    data = {label: hatch for label, _, _, hatch in _bars(panels[2][1][1])}
    assert set(data.values()) == {FEW_HATCH}
    y = {label: hatch for label, _, _, hatch in _bars(panels[1][1][1])}
    assert set(y.values()) == {None}


def test_the_legend_names_the_axes_and_the_hatching(figure):
    from ipao.report.methods import AXIS_LABELS

    fig, _ = figure
    (legend,) = fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    for axis in ("study", "predictor", "horizon", "start plan", "data", "other"):
        assert AXIS_LABELS[axis] in texts
    assert AXIS_LABELS["timing"] not in texts                  # no row varies it
    assert any("fewer scenarios than the study's 500" in t for t in texts)
    assert any("two axes" in t for t in texts)


def test_every_key_of_a_variant_names_an_axis_with_a_colour():
    from ipao.core.config import IpaoVariant, load_ablations, variant_axes
    from ipao.report.methods import AXIS_COLORS, AXIS_LABELS, AXIS_ORDER

    for f in dataclasses.fields(IpaoVariant):
        if f.name != "description":
            assert f.metadata.get("axis") in AXIS_COLORS, f.name
    assert set(AXIS_COLORS) == set(AXIS_ORDER) == set(AXIS_LABELS)
    v = load_ablations()
    assert variant_axes(v["study"]) == ()
    assert variant_axes(v["rest-occupancy"]) == variant_axes(v["future-nominal"]) == ("rest-dose model",)
    assert variant_axes(v["oracle-horizon-field"]) == ("predictor", "horizon")
    assert variant_axes(v["field-expected"]) == ("horizon",)  # horizon and in-horizon: one axis
