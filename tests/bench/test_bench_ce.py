"""`vpnav bench ce` runs end to end on a generated house and prints its table."""

from __future__ import annotations

from vpnav.cli import main


def test_bench_ce_reports_steps_panoramas_geodesic_queries_and_vpnet_ce_steps(capsys):
    assert main(["bench", "ce", "--steps", "640", "--panoramas", "16", "--view-size", "16",
                 "--high-level-steps", "20"]) == 0
    out = capsys.readouterr().out
    assert "one generated house" in out and "walkable cells" in out
    rows = [line for line in out.splitlines() if line.startswith("| ") and "quantity" not in line]
    assert len(rows) == 4 and "VPNet-CE high-level steps/s" in rows[3]
    for row in rows:
        measured = float(row.split("|")[2].replace(",", ""))
        assert measured > 0
