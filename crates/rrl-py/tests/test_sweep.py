"""Sweeps on Ray and locally, resumed after a kill, and the robustness study."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import rrl
from rrl import study, sweeps as sweep

ROOT = Path(__file__).resolve().parents[3]
EXAMPLES = ROOT / "examples"
RRL_BIN = Path(os.environ.get("RRL_BIN", ROOT / "target" / "debug" / "rrl"))
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


def grid(**axes):
    base = {"ambiguity": {"set": "sa-rect-l1", "support": "nominal"},
            "solver": {"algorithm": "ppi", "tolerance": 1e-9}}
    return sweep.Sweep(base=base, axes=axes)


DOMAINS = [{"source": "river-swim", "gamma": 0.9},
           {"source": "machine-replacement", "gamma": 0.9},
           {"source": "garnet", "states": 12, "actions": 3, "seed": 4, "gamma": 0.9}]


def test_cells_are_a_stable_cartesian_grid():
    g = grid(mdp=DOMAINS, **{"ambiguity.radius": [0.0, 0.05, 0.1, 0.2]})
    cells = g.cells()
    assert len(cells) == 12 and len({c for c, _ in cells}) == 12
    assert [c for c, _ in cells] == [c for c, _ in g.cells()]
    assert cells[1][1]["ambiguity"]["radius"] == 0.05
    assert cells[4][1]["mdp"]["source"] == "machine-replacement"
    ranged = sweep.Sweep(base={}, axes={"mdp.seed": {"range": [0, 5]}}).cells()
    assert [p["mdp"]["seed"] for _, p in ranged] == [0, 1, 2, 3, 4]


def test_a_ray_sweep_equals_rrl_solve_cell_by_cell(tmp_path):
    pytest.importorskip("ray")
    g = grid(mdp=DOMAINS, **{"ambiguity.radius": [0.0, 0.05, 0.1, 0.2]})
    rows = sweep.run(g, tmp_path / "out", engine="ray", workers=2, quiet=True)
    assert len(rows) == 12 and all(r["status"] == "converged" for r in rows)
    table = sweep.read_table(tmp_path / "out")
    assert sorted(r["id"] for r in table) == sorted(r["id"] for r in rows)
    for cid, problem in g.cells():
        payload = json.loads((tmp_path / "out" / "cells" / f"{cid}.json").read_text())
        toml = tmp_path / f"{cid}.toml"
        toml.write_text(rrl.Problem.from_dict(problem).to_toml())
        cli = json.loads(subprocess.run([str(RRL_BIN), "--quiet", "solve", str(toml), "-o", "-"],
                                        check=True, capture_output=True, text=True).stdout)
        doc = payload["result"]
        for key in ("status", "objective", "worst_case", "values", "policy", "occupancy",
                    "kernel", "iterations"):
            assert doc[key] == cli[key], (cid, key)


def test_bad_cells_and_crashed_workers_do_not_stop_a_sweep(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    g = grid(mdp=DOMAINS[:2], **{"ambiguity.radius": [0.1, -1.0]})
    crash = g.cells()[0][0]
    marker = tmp_path / "crashed"
    monkeypatch.setenv("RRL_SWEEP_TEST_CRASH", f"{crash}:{marker}")
    rows = sweep.run(g, tmp_path / "out", engine="ray", workers=2, quiet=True)
    assert marker.exists(), "the crash hook did not fire"
    by_id = {r["id"]: r for r in rows}
    assert by_id[crash]["status"] == "converged"  # retried after its worker died
    bad = [r for r in rows if r["status"] == "bad-input"]
    assert len(bad) == 2 and all("radius" in r["message"] for r in bad)


def test_a_killed_sweep_resumes_with_every_cell_once(tmp_path):
    base = {"ambiguity": {"set": "s-rect-l1", "radius": 0.1},
            "utility": {"kind": "state-entropy", "occupancy": "normalized"},
            "solver": {"algorithm": "algorithm1", "mode": "exact", "k": 40, "k2": 40}}
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(
        '[problem.mdp]\nsource = "garnet"\nstates = 8\nactions = 3\ngamma = 0.9\n'
        '[problem.ambiguity]\nset = "s-rect-l1"\nradius = 0.1\n'
        '[problem.utility]\nkind = "state-entropy"\noccupancy = "normalized"\n'
        '[problem.solver]\nalgorithm = "algorithm1"\nmode = "exact"\nk = 40\nk2 = 40\n'
        '[axes]\n"mdp.seed" = { range = [0, 24] }\n')
    assert base  # the same problem as the file's tables
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "rrl", "sweep", str(sweep_file), "--out", str(out),
           "--engine", "local", "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True)
    cells = out / "cells"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(cells.glob("*.json"))) < 4:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = {p.name: p.stat().st_mtime_ns for p in cells.glob("*.json")}
    assert 4 <= len(first) < 24, len(first)
    assert not (out / "results.parquet").exists()
    # Without --resume the folder is refused; with it every cell ends up there exactly once.
    assert subprocess.run(cmd).returncode == 2
    assert subprocess.run(cmd + ["--resume"]).returncode == 0
    table = sweep.read_table(out)
    assert len(table) == 24 and len({r["id"] for r in table}) == 24
    for name, mtime in first.items():
        assert (cells / name).stat().st_mtime_ns == mtime, f"{name} was rerun"


def test_the_robustness_study_on_river_swim(tmp_path):
    problem = rrl.Problem.from_toml(
        '[mdp]\nsource = "river-swim"\nstates = 6\ngamma = 0.99\n'
        '[ambiguity]\nset = "sa-rect-l1"\nradius = 0.1\nsupport = "full"\n')
    radii = [0.05, 0.5]
    report = study.robustness(problem, radii, perturbations=20, distances=[0.0, 0.1, 0.5],
                              seed=1, out=tmp_path, engine="local", workers=2)
    worst = np.asarray(report["worst_case"]["values"])  # policies x [0] + radii
    rows = report["perturbations"]
    # At perturbation 0 every policy's return is its nominal value (worst case at radius 0).
    for i, name in enumerate(report["policies"]):
        r0 = [r for r in rows if r["policy"] == name and r["distance"] == 0.0][0]
        assert r0["mean"] == pytest.approx(worst[i, 0], rel=1e-12)
        assert r0["worst"] == pytest.approx(worst[i, 0], rel=1e-12)
    for j, radius in enumerate(radii, start=1):
        # The robust policy's worst case at its own radius is the robust DP value, and at
        # least the nominal policy's worst case there (rewards).
        assert worst[j, j] == pytest.approx(report["solved_objective"][j], rel=1e-6)
        assert worst[j, j] >= worst[0, j] - 1e-6
    for f in ("summary.json", "perturbations.csv", "worst_case.csv", "returns.png",
              "returns.svg", "worst_case.png", "worst_case.svg"):
        assert (tmp_path / f).stat().st_size > 0, f
