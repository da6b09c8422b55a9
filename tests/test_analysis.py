"""paired_table: every case against reference cases, the same numbers as paired_difference."""

import math

import numpy as np
import pytest

from torchbamdp.analysis import paired_difference, paired_table


def test_paired_table_equals_paired_difference_and_counts_better_trials():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=12)
    a = ref + 0.5 + 0.1 * rng.normal(size=12)
    b = ref - 0.2 + rng.normal(size=12)
    df = paired_table({"ref": ref, "a": a, "b": b, "short": a[:5]}, against=["ref", "missing"])
    assert list(df["case"]) == ["ref", "a", "b", "short"]
    row = df.set_index("case").loc["a"]
    st = paired_difference(a, ref)
    assert row["diff_vs_ref"] == pytest.approx(st.diff, rel=1e-12)
    assert row["se_vs_ref"] == pytest.approx(st.se, rel=1e-12)
    assert row["p_vs_ref"] == pytest.approx(st.p_value, rel=1e-12)
    assert (row["ci_low_vs_ref"], row["ci_high_vs_ref"]) == pytest.approx((st.ci_low, st.ci_high))
    assert row["better_vs_ref"] == int((a > ref).sum())
    assert row["mean"] == pytest.approx(a.mean()) and row["sem"] == pytest.approx(a.std(ddof=1) / math.sqrt(12))
    # the reference itself and a sample on other trials get no difference (never an unpaired one)
    assert math.isnan(df.set_index("case").loc["ref", "diff_vs_ref"])
    assert math.isnan(df.set_index("case").loc["short", "diff_vs_ref"])
    assert not any("missing" in c for c in df.columns)


def test_paired_table_rejects_empty_input():
    with pytest.raises(ValueError, match="totals"):
        paired_table({}, against=["x"])
