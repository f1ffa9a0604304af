"""fsitl report / plot: CLI output, JSON keys, atomic outputs, PNGs, bad input, 50 drones."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import HOME, scenario_dict
from gcs_synth import SynthState, write_synthetic_tlog
from test_metrics import REPORT_KEYS

from gcs_tools.cli import main
from gcs_tools.report import build_report, write_flight_outputs
from scenarios import Scenario, parse_scenario

PNG = b"\x89PNG\r\n\x1a\n"


def test_report_json_cli(known_tlog: Path, scenario_file: Path,
                         capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["report", str(known_tlog), "--scenario", str(scenario_file), "--method",
               "traditional", "--seed", "3", "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert list(r) == REPORT_KEYS
    assert r["method"] == "traditional" and r["seed"] == 3 and r["collisions"] == 2


def test_report_markdown_cli(known_tlog: Path, scenario_file: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(known_tlog), "--scenario", str(scenario_file)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("# Flight report: synthetic_three")
    assert "| collisions | 2 |" in out and "| 3 | 6.000 |" in out


def test_report_without_scenario_defaults(known_tlog: Path) -> None:
    r = build_report(known_tlog, None)
    assert r["scenario"] == "unknown" and r["method"] == "unknown" and r["seed"] == 0
    assert r["leader_deviation_m"] is None and r["obstacle_clearance_m"] is None
    assert r["convergence_time_s"] is None  # every pair at 4 m: 2-3 sits at 8 m
    assert r["min_separation_m"] == pytest.approx(1.0, abs=0.02)


def test_write_flight_outputs(known_tlog: Path, scenario: Scenario, tmp_path: Path) -> None:
    out = tmp_path / "out"
    rep = write_flight_outputs(known_tlog, scenario, out, "improved", 1)
    assert json.loads((out / "report.json").read_text()) == rep.to_json_dict()
    assert "Method **improved**, seed **1**" in (out / "report.md").read_text()
    for name in ("trajectories", "pair_distances", "tracking", "obstacle_distance"):
        data = (out / f"{name}.png").read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000
    assert not list(out.glob(".*tmp*"))  # no temp files left behind


def test_plot_cli_no_obstacles(known_tlog: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    scen = tmp_path / "s.yaml"
    scen.write_text(yaml.safe_dump(scenario_dict(obstacles=False)))
    assert main(["plot", str(known_tlog), "--scenario", str(scen), "--out",
                 str(tmp_path / "p")]) == 0
    names = sorted(p.name for p in (tmp_path / "p").glob("*.png"))
    assert names == ["pair_distances.png", "tracking.png", "trajectories.png"]
    assert capsys.readouterr().out.count(".png") == 3


@pytest.mark.parametrize("cmd", ["report", "plot"])
def test_bad_inputs_exit_2(cmd: str, tmp_path: Path, known_tlog: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    extra = ["--out", str(tmp_path / "o")] if cmd == "plot" else []
    assert main([cmd, str(tmp_path / "missing.tlog"), *extra]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nduration_s: -1\n")
    assert main([cmd, str(known_tlog), "--scenario", str(bad), *extra]) == 2
    assert "duration_s" in capsys.readouterr().err
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert main([cmd, str(empty), *extra]) == 2
    assert "no vehicle positions" in capsys.readouterr().err


def test_fifty_drones_envelope(tmp_path: Path) -> None:
    n = 50
    ring = {s: (20.0 * math.cos(2 * math.pi * s / n), 20.0 * math.sin(2 * math.pi * s / n))
            for s in range(1, n + 1)}
    d = scenario_dict(obstacles=False)
    d["drones"] = [{"id": s, "role": "leader" if s == 1 else "follower",
                    "start": {"x_m": ring[s][0], "y_m": ring[s][1], "alt_m": 100.0}}
                   for s in range(1, n + 1)]
    d["formation"] = {"slots": {s: {"x_m": ring[s][0], "y_m": ring[s][1], "alt_m": 0.0}
                                for s in range(1, n + 1)}}
    scen = parse_scenario(d)
    tlog = tmp_path / "fifty.tlog"

    def state(s: int, k: int) -> SynthState:
        return SynthState(x_m=1.8 * k + ring[s][0], y_m=ring[s][1], alt_m=100.0)

    write_synthetic_tlog(tlog, HOME, range(1, n + 1), 21, state)
    rep = write_flight_outputs(tlog, scen, tmp_path / "o", "improved", 0)
    chord = 2 * 20.0 * math.sin(math.pi / n)
    assert rep.min_separation_m == pytest.approx(chord, abs=0.03)
    assert rep.convergence_time_s == 0.0 and len(rep.control_effort) == n
    assert (tmp_path / "o" / "pair_distances.png").read_bytes().startswith(PNG)


def test_plots_of_a_fleet_beyond_the_brute_force_limit(tmp_path: Path) -> None:
    # 300 drones: all N(N-1)/2 pair series are not computed (at 10,000 they would need
    # 112 GiB), trajectories show an evenly spaced sample; every figure is still written
    import numpy as np

    from gcs_tools.flight_arrays import flight_from_arrays
    from gcs_tools.metrics import BRUTE_FORCE_MAX_N, context_for
    from gcs_tools.plot import MAX_TRAJECTORY_DRONES, skipped_plots, write_plots
    from scenarios.loader import parse_scenario

    n = 300
    assert n > BRUTE_FORCE_MAX_N and n > MAX_TRAJECTORY_DRONES
    sc = parse_scenario({
        "name": "grid300", "duration_s": 2.0,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 0.0},
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 300.0},
                  {"x_m": 5000.0, "y_m": 0.0, "alt_m": 300.0}],
        "topology": {"range_m": 4.5},
        "formation": {"generate": {"shape": "grid", "count": n, "spacing_m": 4.0}}},
        source="test")
    t = np.arange(20, dtype=np.float64) * 0.1
    start = sc.start_positions_m()
    lat = 30.0 + start[:, 0] / 111_000.0
    lon = 120.0 + start[:, 1] / 96_000.0
    gpi = np.zeros((len(t), n, 6), dtype=np.int64)
    gpi[..., 0] = np.round(lat * 1e7)
    gpi[..., 1] = np.round(lon * 1e7)[None, :] + (t[:, None] * 18.0 / 96_000.0 * 1e7).astype(int)
    gpi[..., 2] = 300_000
    gpi[..., 4] = 1800
    flight = flight_from_arrays(tmp_path / "f.npz", sc.drone_ids, t, gpi, sc.home)
    paths = write_plots(flight, context_for(sc, flight), tmp_path, "improved", 0)
    for name in ("trajectories.png", "pair_distances.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    # positions only (a flight.npz): no attitude to draw, so no empty tracking figure,
    # and the reason is given
    assert not (tmp_path / "tracking.png").exists()
    assert [p.name for p in paths] == ["trajectories.png", "pair_distances.png"]
    assert len(skipped_plots(flight)) == 1 and "tracking.png" in skipped_plots(flight)[0]


def test_many_drones_are_drawn_as_collections_with_each_one_line(known_tlog: Path) -> None:
    # above MAX_LEGEND each panel's lines are one LineCollection: every shown drone's track
    # is one of its segments, in flight order, and the extents are the tracks' own
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.collections import LineCollection

    from gcs_tools.plot import _draw_unlabelled
    from gcs_tools.tlog import FlightLog

    flight = FlightLog.load(known_tlog, HOME)
    shown = list(flight.vehicles)
    fig, (top, rel, alt) = plt.subplots(1, 3)
    leader = flight.vehicles[shown[0]]
    xs, ys = _draw_unlabelled(top, rel, alt, flight, shown, leader)
    lines = [c for c in top.collections if isinstance(c, LineCollection)]
    assert len(lines) == 1 and len(lines[0].get_segments()) == len(shown)
    for seg, s in zip(lines[0].get_segments(), shown, strict=True):
        p = flight.vehicles[s].position
        assert np.array_equal(seg, np.column_stack((p.y_m, p.x_m)))
    assert min(xs) == min(float(flight.vehicles[s].position.x_m.min()) for s in shown)
    assert max(ys) == max(float(flight.vehicles[s].position.y_m.max()) for s in shown)
    rel_lines = [c for c in rel.collections if isinstance(c, LineCollection)]
    assert len(rel_lines[0].get_segments()) == len(shown)
    assert np.allclose(rel_lines[0].get_segments()[0], 0.0)  # the leader about itself
    plt.close(fig)
