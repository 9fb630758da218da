"""`vpnav bench ce` runs end to end on a generated house and prints its table."""

from __future__ import annotations

from vpnav.cli import main
from vpnav.experiments.synth import SynthConfig, build_synth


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


def test_bench_ce_times_vpnet_ce_training_iterations_on_a_world_with_episodes(tmp_path, capsys):
    world = tmp_path / "world"
    build_synth(world, SynthConfig(seed=3, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0,
                                   view_size=16, episodes_per_scene={"train": 4, "val_seen": 0, "val_unseen": 2,
                                                                     "test": 0, "aug_in": 4, "aug_out": 0}),
                workers=1)
    assert main(["bench", "ce", "--data", str(world), "--scans", "1", "--steps", "64", "--panoramas", "16",
                 "--view-size", "16", "--high-level-steps", "4", "--train-iterations", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| VPNet-CE `small` training")]
    assert [row.split("|")[1].strip() for row in rows] == [
        "VPNet-CE `small` training iteration (small, fresh weights), behaviour cloning (s)",
        "VPNet-CE `small` training iteration (small, fresh weights), BC + DAgger (s)"]
    assert all(float(row.split("|")[2]) > 0 for row in rows)
