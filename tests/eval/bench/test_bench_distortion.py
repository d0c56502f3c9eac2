"""``python -m coffee.bench distortion``: medians over the pairs every way solved, ratios to the pinhole."""

from __future__ import annotations

from coffee.eval.bench.distortion import format_table


def test_table_compares_the_pairs_every_way_solved(capsys):
    results = {
        "pinhole": [[1.0, 0.5], [2.0, 0.5], [180.0, 180.0], [4.0, 0.5]],
        "-0.2 0.05 0 0/ignored": [[3.0, 1.0], [5.0, 1.0], [1.0, 1.0], [180.0, 180.0]],
        "-0.2 0.05 0 0/frames": [[1.5, 1.0], [2.5, 1.0], [1.0, 1.0], [2.0, 1.0]],
    }
    lines = format_table(results).splitlines()
    assert len(lines) == 2 + 3
    pinhole, ignored, frames = (line.split(" | ") for line in lines[2:])
    # Pairs 0 and 1 are the ones all three solved: medians 1.5, 4.0, 2.0.
    assert pinhole[3] == "2" and pinhole[4] == "1.500" and pinhole[2] == "3/4"
    assert ignored[4] == "4.000" and ignored[5] == "2.67x" and ignored[2] == "3/4"
    assert frames[4] == "2.000" and frames[5] == "1.33x" and frames[6] == "1.75"
