"""``gcs sim``: prints one line per vehicle and serves MAVLink on the announced ports."""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import pytest

from gcs.commands import sim
from tests.sim_support import GcsSocket, free_udp_base

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _args(**kw: object) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    ns = parser.parse_args([str(kw.pop("scenario"))])
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


@pytest.mark.skipif(not (SCENARIOS / "two_drones.yaml").exists(), reason="scenario file not present")
def test_gcs_sim_announces_vehicles_and_heartbeats(capsys: pytest.CaptureFixture[str]) -> None:
    base = free_udp_base(2)
    gcs = GcsSocket(base + 1)
    stop = threading.Event()
    args = _args(scenario=SCENARIOS / "two_drones.yaml", base_port=base, gcs_port=0,
                 local_base_port=free_udp_base(2), autopilot="ardupilot")
    t = threading.Thread(target=lambda: sim.run(args, stop))
    t.start()
    try:
        deadline = time.monotonic() + 5.0
        hb = None
        while hb is None and time.monotonic() < deadline:
            hb = next((m for m in gcs.drain() if m.get_type() == "HEARTBEAT"), None)
            time.sleep(0.05)
        assert hb is not None and hb.get_srcSystem() == 2 and hb.autopilot == 3
    finally:
        stop.set()
        t.join(5.0)
        gcs.close()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "system id" in ln]
    assert len(lines) == 2
    assert f"127.0.0.1:{base + 1}" in lines[1]


def test_gcs_sim_bad_file_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    assert sim.run(_args(scenario=bad)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gcs sim:")
