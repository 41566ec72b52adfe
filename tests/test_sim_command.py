"""``gcs sim``: prints one line per vehicle and serves MAVLink on the announced ports."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from gcs.commands import sim
from mavlink_bridge.ports import udp_ports_free
from tests.sim_support import GcsSocket, free_udp_base

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
GCS = ROOT / ".venv" / "bin" / "gcs"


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


def _ports_free(base: int, n: int) -> bool:
    return udp_ports_free(base, n)


@pytest.mark.skipif(not (SCENARIOS / "two_drones.yaml").exists(), reason="scenario file not present")
def test_sigterm_in_process_closes_every_socket_and_returns_0(capsys: pytest.CaptureFixture[str]) -> None:
    # run() in the main thread installs the handlers; a timer sends this process SIGTERM.
    local = free_udp_base(2)
    args = _args(scenario=SCENARIOS / "two_drones.yaml", base_port=free_udp_base(2), gcs_port=0, local_base_port=local)
    bound_while_running: list[bool] = []

    def terminate() -> None:
        bound_while_running.append(not _ports_free(local, 2))
        os.kill(os.getpid(), signal.SIGTERM)

    timer = threading.Timer(1.5, terminate)
    timer.start()
    before = signal.getsignal(signal.SIGTERM)
    try:
        code = sim.run(args)
    finally:
        timer.cancel()
    assert code == 0
    assert bound_while_running == [True]
    assert _ports_free(local, 2), "sockets left open after SIGTERM"
    assert signal.getsignal(signal.SIGTERM) == before  # handlers restored
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["gcs sim: stopped (SIGTERM)"]


@pytest.mark.skipif(not (SCENARIOS / "two_drones.yaml").exists() or not GCS.exists(), reason="scenario or gcs missing")
@pytest.mark.parametrize(("sig", "name"), [(signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "Ctrl-C")])
def test_gcs_sim_process_stops_cleanly_on_sigterm_and_ctrl_c(sig: signal.Signals, name: str) -> None:
    local = free_udp_base(2)
    proc = subprocess.Popen(
        [str(GCS), "sim", str(SCENARIOS / "two_drones.yaml"), "--base-port", str(free_udp_base(2)),
         "--gcs-port", "0", "--local-base-port", str(local)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 20.0
        line = ""
        while "running" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert "running" in line
        assert not _ports_free(local, 2)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert err.strip().splitlines() == [f"gcs sim: stopped ({name})"]
    assert _ports_free(local, 2)


def test_gcs_sim_bad_signing_key_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    key = tmp_path / "short.key"
    key.write_text("abcd\n")
    assert sim.run(_args(scenario=SCENARIOS / "two_drones.yaml", signing_key=str(key))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--signing-key" in err[0] and str(key) in err[0]


@pytest.mark.skipif(not (SCENARIOS / "two_drones.yaml").exists(), reason="scenario file not present")
def test_gcs_sim_with_a_signing_key_signs_every_frame(tmp_path: Path) -> None:
    from mavlink_bridge.signing import SigningConfig, apply_signing

    key = bytes(range(1, 33))
    path = tmp_path / "fleet.key"
    path.write_text(key.hex())
    base = free_udp_base(2)
    gcs = GcsSocket(base)
    apply_signing(gcs.parser, SigningConfig(key))
    stop = threading.Event()
    args = _args(scenario=SCENARIOS / "two_drones.yaml", base_port=base, gcs_port=0,
                 local_base_port=free_udp_base(2), signing_key=str(path))
    t = threading.Thread(target=lambda: sim.run(args, stop))
    t.start()
    try:
        deadline = time.monotonic() + 5.0
        while len(gcs.received) < 10 and time.monotonic() < deadline:
            gcs.drain()
            time.sleep(0.05)
        assert len(gcs.received) >= 10 and all(m.get_signed() for m in gcs.received)
    finally:
        stop.set()
        t.join(5.0)
        gcs.close()
