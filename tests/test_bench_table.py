"""`make bench`'s table: every ratio names its baseline; a row without one shows no ratio."""

from bench.__main__ import print_rows


def test_ratios_need_a_named_baseline(capsys):
    print_rows([
        {"name": "with", "baseline": "naive loop", "baseline_s": 2.0, "ours_s": 0.5, "ratio": 4.0},
        {"name": "alone", "baseline": "", "baseline_s": None, "ours_s": 0.5, "ratio": 1.0},
    ], title="t")
    out = capsys.readouterr().out
    lines = {line.split("│")[1].strip(): line for line in out.splitlines() if line.count("│") > 3}
    assert "4.00x" in lines["with"] and "naive loop" in lines["with"]
    assert "x" not in lines["alone"].split("│")[5]  # the ratio cell of the row without a baseline is empty
