"""`gcs plan` and `gcs check` from the operator's side: exit codes and what they say."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main

ROOT = Path(__file__).resolve().parents[1]
SINGLE = ROOT / "scenarios" / "single_drone.yaml"


@pytest.fixture(scope="module")
def single_plan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plan") / "single.plan.json"
    assert main(["plan", str(SINGLE), "-o", str(out), "-q"]) == 0
    return out


def test_plan_writes_a_satisfying_plan(single_plan: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(single_plan.read_text())
    assert doc["format"] == "stl-fleet-plan/1" and doc["frame"] == "ENU"
    assert doc["robustness"]["exact"] > 0
    assert all(v > 0 for v in doc["robustness"]["requirements"].values())
    n = round(doc["horizon"] / doc["dt"]) + 1
    assert all(len(v["t"]) == n for v in doc["vehicles"].values())


def test_check_recomputes_and_agrees(single_plan: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(SINGLE), str(single_plan), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    stored = json.loads(single_plan.read_text())["robustness"]
    assert out["satisfied"] is True
    assert out["exact"] == pytest.approx(stored["exact"], abs=1e-4)
    assert set(out["requirements"]) == set(stored["requirements"])
    assert all(v >= -1e-9 for v in out["limits"].values())  # round-off of the finite differences
    assert out["flyable"] is True


def test_check_names_a_violated_requirement(single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(single_plan.read_text())
    veh = next(iter(doc["vehicles"].values()))
    # Never come home: stay at the last task position for the rest of the mission.
    pos = np.asarray(veh["position"])
    k = len(pos) // 2
    pos[k:] = pos[k]
    veh["position"] = pos.tolist()
    vel = np.asarray(veh["velocity"])
    vel[k:] = 0.0
    veh["velocity"] = vel.tolist()
    bad = tmp_path / "bad.plan.json"
    bad.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["check", str(SINGLE), str(bad)]) == 1
    err = capsys.readouterr().err
    assert "VIOLATED home:" in err


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("name: x\ntiming: {dt: 0.1, horizon: 5\n", "line"),
        ("name: x\nbogus_key: 1\n", "bogus_key"),
    ],
)
def test_bad_scenarios_exit_2_with_one_line(text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["plan", str(path), "-o", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "bad.yaml" in err
    assert not (tmp_path / "p.json").exists()


def test_check_refuses_a_garbled_plan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "garbled.json"
    bad.write_text('{"format": "stl-fleet-plan/1", "frame": "ENU", "vehicles": {"uav1": {"t": [0, 1], "position": [[0, 0, NaN]]}}}')
    assert main(["check", str(SINGLE), str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "garbled.json" in err


def test_seed_only_plan_has_no_smooth_robustness(tmp_path: Path) -> None:
    out = tmp_path / "seed.plan.json"
    code = main(["plan", str(SINGLE), "-o", str(out), "--seed-only", "-q"])
    doc = json.loads(out.read_text())
    exact = doc["robustness"]["exact"]
    # A seed may be thin, but it is written and judged: the exit code follows its own robustness.
    assert isinstance(exact, float)
    assert code == (0 if exact > 0 and all(v > 0 for v in doc["robustness"]["requirements"].values()) else 1)
    assert doc["solver"]["source"] == "seed"
