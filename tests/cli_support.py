"""Shared CLI test helpers: the bundled single-drone plan and the one-line error check."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs.cli import main

ROOT = Path(__file__).resolve().parents[1]
SINGLE = ROOT / "scenarios" / "single_drone.yaml"


@pytest.fixture(scope="module")
def single_plan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``gcs plan`` of scenarios/single_drone.yaml, once per module."""
    out = tmp_path_factory.mktemp("plan") / "single.plan.json"
    assert main(["plan", str(SINGLE), "-o", str(out), "-q"]) == 0
    return out


def one_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The single stderr line a refused command printed (fails when there are more or none)."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]
