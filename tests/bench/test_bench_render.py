"""`vpnav bench render` runs end to end on a generated house and prints its table and verdict."""

from __future__ import annotations

import re

from vpnav.cli import main


def test_bench_render_reports_the_three_rates_and_the_ratio(capsys):
    assert main(["bench", "render", "--panoramas", "2", "--size", "8", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "2 panoramas of 36 views 8 x 8 = 4608 rays per batch" in out and "core" in out
    rows = {line[:24].strip(): line[24:].split() for line in out.splitlines()[2:5]}
    assert list(rows) == ["raw Embree first hit", "renderer (rgb + depth)", "renderer + pixstats"]
    assert all(float(cpu_ms) >= 0 and float(pano_per_s) > 0 for cpu_ms, _, pano_per_s, *_ in rows.values())
    assert rows["raw Embree first hit"][-1] == "1.00"
    ratio = re.search(r"rgb \+ depth at (\d\.\d\d) of the raw Embree ray rate \((meets|misses) the 0.8 target\); "
                      r"CPU seconds, best of 1 rounds", out)
    assert ratio is not None and ratio.group(1) == rows["renderer (rgb + depth)"][-1]
