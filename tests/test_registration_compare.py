"""``python -m ipao.dicom.registration_compare`` (issue 33 item 4): the registration set-ups
against a phantom's exact deformation. The run on tiny (export, one phase, demons, ~30 s) is
slow; the bad-input refusals stop before any export."""

import pandas as pd
import pytest

pytest.importorskip("pydicom")
pytest.importorskip("SimpleITK")

from ipao.dicom.registration_compare import (  # noqa: E402
    CSV_NAME,
    REGIONS,
    SUMMARY_NAME,
    main,
    merge_rows,
    parse_phases,
    parse_setups,
)


@pytest.mark.parametrize("argv, says", [
    (["nosuchphantom"], "nosuchphantom"),
    (["tiny", "--phases", "0"], "reference phase"),
    (["tiny", "--phases", "5,12"], "phase 12"),
    (["tiny", "--phases", "five"], "'five'"),
    (["tiny", "--setups", "demons,elastix"], "'elastix'"),
    (["tiny", "--threads", "0"], "--threads"),
])
def test_bad_input_is_one_line_and_exit_code_2(argv, says, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and says in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_parsers_keep_the_order_and_drop_repeats():
    assert parse_phases("8, 2,8", reference_phase=0) == [8, 2]
    assert parse_setups("sliding,demons,sliding") == ["sliding", "demons"]


def test_a_new_run_replaces_only_its_own_rows(tmp_path):
    path = tmp_path / CSV_NAME
    old = pd.DataFrame({"phantom": ["P101"] * 3, "phase": [5, 5, 2],
                        "setup": ["bspline", "demons", "demons"], "itv_mean_mm": [3.0, 1.0, 0.5]})
    old.to_csv(path, index=False)
    new = pd.DataFrame({"phantom": ["P101"], "phase": [5], "setup": ["demons"],
                        "itv_mean_mm": [0.9]})
    merged = merge_rows(path, new)
    assert list(zip(merged.phase, merged.setup, merged.itv_mean_mm, strict=True)) == [
        (2, "demons", 0.5), (5, "demons", 0.9), (5, "bspline", 3.0)]


@pytest.mark.slow
def test_tiny_demons_phase_5_follows_the_tumour(tmp_path):
    """Tiny's export, phase 5 (largest motion), demons on one thread: one row, and the error
    inside the ITV well below the tumour's motion there (7.2 mm), within the round trip's
    targets (1 mm mean, 2 mm p95)."""
    out = tmp_path / "reg"
    assert main(["tiny", "--phases", "5", "--setups", "demons", "--out", str(out)]) == 0
    table = pd.read_csv(out / CSV_NAME, comment="#")
    assert list(zip(table.phantom, table.phase, table.setup, strict=True)) == [("tiny", 5, "demons")]
    r = table.iloc[0]
    assert r.itv_true_mean_mm > 5.0  # the tumour moves: a small error means something
    assert r.itv_mean_mm < 0.2 * r.itv_true_mean_mm
    assert r.itv_mean_mm <= 1.0 and r.itv_p95_mm <= 2.0
    assert r.sitk_threads == 1 and 0 < r.forward_wall_s <= r.phase_wall_s
    assert all(r[f"{k}_voxels"] > 0 for k in REGIONS)
    assert r.ic_mean_mm > 0 and r.jacobian_min > 0
    text = (out / SUMMARY_NAME).read_text()
    assert "### tiny, phase 5" in text and "registration_compare tiny --phases 5" in text
