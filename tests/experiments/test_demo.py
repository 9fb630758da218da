"""The discrete demo's report (the whole demo runs in `make demo`, too long for a test)."""

from __future__ import annotations

import json
import math

from vpnav.eval.metrics import average_metrics, reading_averages
from vpnav.experiments.demo import Stages, _averages, write_report


def test_the_report_shows_the_route_reading_of_agents_that_read(tmp_path):
    rows = [{"TL": 9.0, "NE": 1.0, "SR": sr, "OSR": sr, "SPL": sr, "nDTW": 50.0, "SDTW": 40.0, "CLS": 60.0,
             "route_moves_right": right, "route_moves": 3, "route_read": 100.0 * (right == 3)}
            for sr, right in ((100.0, 3), (100.0, 3), (0.0, 1), (100.0, 2))]
    vpnet = tmp_path / "eval" / "vpnet_val_unseen"
    vpnet.mkdir(parents=True)
    (vpnet / "metrics_per_episode.json").write_text(json.dumps(rows))
    (vpnet / "trajectories").mkdir()
    for path_id in (7, 3, 5):
        (vpnet / "trajectories" / f"{path_id}.png").write_bytes(b"")
    averages = _averages(vpnet)
    assert averages["route_read"] == 50.0 and averages["route_moves_read"] == 75.0
    assert averages["SR_read"] == 100.0 and averages["SR_misread"] == 50.0 and averages["SR"] == 75.0
    follower = average_metrics(rows)  # an agent without a reader: no reading columns
    assert reading_averages([{k: v for k, v in r.items() if not k.startswith("route")} for r in rows]) == {}
    report = write_report(tmp_path, Stages(lambda argv: 0), {("follower", "val_unseen"): follower,
                                                            ("vpnet", "val_unseen"): averages}, None, 60.0)
    text = report.read_text()
    assert "## Route reading" in text
    assert "| vpnet | val_unseen | 50.00 | 75.00 | 100.00 | 50.00 |" in text
    assert "| follower | val_unseen | 50.00" not in text
    shown = [line for line in text.splitlines() if line.startswith("![vpnet")]
    assert shown == ["![vpnet 3](eval/vpnet_val_unseen/trajectories/3.png)",
                     "![vpnet 5](eval/vpnet_val_unseen/trajectories/5.png)"]  # REPORT_PICTURES of them
    all_read = reading_averages([r for r in rows if r["route_read"] > 0])
    assert all_read["route_read"] == 100.0 and math.isnan(all_read["SR_misread"])
