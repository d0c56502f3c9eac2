"""``python -m coffee.bench uncertainty`` prints the covariance's calibration for both geometries."""

from __future__ import annotations

from coffee.eval.bench import main


def test_bench_uncertainty_prints_a_row_per_geometry(capsys):
    main(["uncertainty", "--scenes", "12", "--noise-px", "1.0"])
    out = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in out[2:]}
    assert set(rows) == {"approach", "close"}, out
    for poses, rot_median, rot_in, dir_median, dir_in, sigma in rows.values():
        assert poses == 12 and rot_median > 0 and dir_median > 0 and 0 <= rot_in <= 1 and 0 <= dir_in <= 1
        assert abs(sigma - 1.0) < 0.25  # the added noise, read off the residuals
