"""Regression tests for problems found by the product review (one test per bug)."""

from __future__ import annotations

import json
import os
import stat
import threading
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.plan_file import write_json_atomic
from tests.cli_support import (  # single_plan: the fixture in tests/conftest.py
    ROOT,
    SINGLE,
    one_error,
)


def _no_planning(monkeypatch: pytest.MonkeyPatch) -> None:
    import planning.pipeline

    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("planned although the output cannot be written")

    monkeypatch.setattr(planning.pipeline, "plan_mission", refuse)


def test_atomic_write_to_a_fifo_writes_through_and_keeps_the_fifo(tmp_path: Path) -> None:
    # `-o /dev/stdout` or a device: renaming a temporary file over it (as root)
    # replaced the device node with a regular file.
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()), daemon=True)
    reader.start()
    write_json_atomic({"a": 1}, fifo)
    reader.join(timeout=5)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert json.loads(got[0]) == {"a": 1}


def test_atomic_write_through_a_symlink_keeps_the_link(tmp_path: Path) -> None:
    target = tmp_path / "real.json"
    target.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_json_atomic({"b": 2}, link)
    assert link.is_symlink()
    assert json.loads(target.read_text()) == {"b": 2}


def test_atomic_write_mode_follows_the_umask(tmp_path: Path) -> None:
    # mkstemp made every plan and verdict file 0600.
    old = os.umask(0o022)
    try:
        p = write_json_atomic({}, tmp_path / "p.json")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o644


def test_plan_refuses_an_output_under_a_file_before_planning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was "File exists", and only after the whole optimisation had run.
    _no_planning(monkeypatch)
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["plan", str(SINGLE), "-q", "-o", str(afile / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write" in err[0] and "Not a directory" in err[0]


def test_plan_refuses_a_directory_output_before_planning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _no_planning(monkeypatch)
    assert main(["plan", str(SINGLE), "-q", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path) in err[0] and "directory" in err[0]
    assert list(tmp_path.iterdir()) == []  # no probe left behind




def test_fly_fault_with_a_non_number_names_the_option(
    single_plan: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was "gcs fly: could not convert string to float: 'x'".
    assert main(["fly", str(SINGLE), str(single_plan), "--sim", "--gust", "uav1:x:3,0,0:1"]) == 2
    assert "--gust" in one_error(capsys)
    assert main(["fly", str(SINGLE), str(single_plan), "--sim", "--wind", "1,a,0"]) == 2
    assert "--wind" in one_error(capsys)


def test_fly_unwritable_record_is_refused_without_traceback(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was a FileNotFoundError traceback from the flight log, exit 1.
    afile = tmp_path / "afile"
    afile.write_text("x")
    rc = main(["fly", str(SINGLE), str(single_plan), "--sim", "--record", str(afile / "f.rrd")])
    assert rc == 2
    line = one_error(capsys)
    assert "cannot write the flight log" in line and str(afile) in line


def test_fly_sim_with_connect_says_they_exclude_each_other(
    single_plan: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was "say where the vehicles are: --sim, or --connect ...", which is what the user did.
    rc = main(["fly", str(SINGLE), str(single_plan), "--sim", "--connect", "uav1=udpin:127.0.0.1:30999"])
    assert rc == 2
    assert "cannot be combined" in one_error(capsys)


TWO = ROOT / "scenarios" / "two_drones.yaml"


def test_view_unwritable_output_is_one_line_not_a_traceback(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # rerun raised RuntimeError("Failed to create file ...") straight at the user.
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["view", "--no-spawn", str(single_plan), "-o", str(tmp_path)]) == 2
    assert "cannot write" in one_error(capsys)


def test_view_refuses_a_scenario_the_plan_does_not_belong_to(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "v.rrd"
    assert main(["view", "--no-spawn", str(single_plan), "--scenario", str(TWO), "-o", str(out)]) == 2
    assert "does not match" in one_error(capsys)
    assert not out.exists()


@pytest.mark.parametrize("command", ["export", "upload"])
def test_mission_commands_refuse_a_plan_of_another_scenario(
    command: str, single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # export wrote uav1.plan from single_drone's trajectory placed at two_drones' origin, exit 0.
    args = ["-o", str(tmp_path / "e")] if command == "export" else [
        "--connect", "uav1=udpin:127.0.0.1:30998", "--connect", "uav2=udpin:127.0.0.1:30999", "--timeout", "0.2"]
    assert main([command, str(TWO), str(single_plan), *args]) == 2
    line = one_error(capsys)
    assert "does not match" in line and str(single_plan) in line
    assert not (tmp_path / "e").exists()


def test_export_without_origin_names_the_scenario_file(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["export", str(SINGLE), str(single_plan), "-o", str(tmp_path / "e")]) == 2
    line = one_error(capsys)
    assert str(SINGLE) in line and "origin" in line


def test_report_refuses_another_scenario_and_keeps_the_verdict(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # `gcs report FLIGHT --scenario OTHER.yaml` recomputed and overwrote the flight's verdict files.
    log = tmp_path / "f.jsonl"
    header = {"scenario": str(TWO), "plan": str(tmp_path / "p.json"), "vehicles": ["uav1", "uav2"]}
    log.write_text(json.dumps({"type": "header", **header}) + "\n")
    verdict = tmp_path / "f.verdict.json"
    verdict.write_text('{"keep": true}')
    assert main(["report", str(log), "--scenario", str(SINGLE), "--plan", str(single_plan)]) == 2
    line = one_error(capsys)
    assert "do not match this flight" in line and "uav2" in line
    assert verdict.read_text() == '{"keep": true}'


def test_plan_ctrl_c_swallowed_by_the_solver_still_aborts_without_writing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # CasADi catches the KeyboardInterrupt inside IPOPT and returns the iterate:
    # `gcs plan` then wrote that half-optimised plan over the old one, exit 0.
    import signal

    import planning.pipeline

    def swallowing_solver(*_a: object, progress: object = None, **_k: object) -> object:
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass  # what CasADi does with it
        return object()

    monkeypatch.setattr(planning.pipeline, "plan_mission", swallowing_solver)
    out = tmp_path / "p.json"
    out.write_text("old")
    assert main(["plan", str(SINGLE), "-q", "-o", str(out)]) == 130
    assert "interrupted" in one_error(capsys)
    assert out.read_text() == "old"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_report_says_when_the_flight_log_has_no_end_record(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A ground station killed mid-flight left a log without "end"; the report read like a finished flight.
    log = tmp_path / "f.jsonl"
    header = {"type": "header", "scenario": str(SINGLE), "plan": str(single_plan), "vehicles": ["uav1"]}
    lines = [json.dumps(header)] + [
        json.dumps({"type": "state", "vehicle": "uav1", "t": 0.1 * i, "pos": [1.0, 1.0, 0.5],
                    "vel": [0.0, 0.0, 0.0], "yaw": 0.0, "mode": "OFFBOARD", "armed": True})
        for i in range(10)
    ]
    log.write_text("\n".join(lines) + "\n")
    assert main(["report", str(log)]) == 1
    assert "INCOMPLETE flight log" in capsys.readouterr().out
    with log.open("a") as fh:
        fh.write(json.dumps({"type": "end", "t": 1.0, "reason": "completed"}) + "\n")
    main(["report", str(log)])
    assert "INCOMPLETE" not in capsys.readouterr().out


def test_report_says_when_a_vehicle_clock_ran_slow(
    single_plan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A starved PX4 SIH ran its own clock 6.3 s behind over a CI flight; the summary read like any other.
    log = tmp_path / "f.jsonl"
    header = {"type": "header", "scenario": str(SINGLE), "plan": str(single_plan), "vehicles": ["uav1"]}

    def write(rate: float) -> None:
        lines = [json.dumps(header)] + [
            json.dumps({"type": "state", "vehicle": "uav1", "t": 0.05 * i, "pos": [1.0, 1.0, 0.5],
                        "vel": [0.0, 0.0, 0.0], "yaw": 0.0, "mode": "OFFBOARD", "armed": True,
                        "vt": 30.0 + rate * 0.05 * i, "rx": 0.05 * i + 0.004})
            for i in range(400)  # 20 s
        ] + [json.dumps({"type": "end", "t": 20.0, "reason": "completed"})]
        log.write_text("\n".join(lines) + "\n")

    write(0.95)  # 1 s behind over 20 s
    main(["report", str(log)])
    out = capsys.readouterr().out
    assert "uav1: its own clock fell 0.9" in out and "ran slow" in out, out
    write(0.99)  # 0.2 s: within what an idle SITL does
    main(["report", str(log)])
    assert "clock fell" not in capsys.readouterr().out


def test_output_into_a_closed_pipe_is_no_traceback() -> None:
    # `gcs check S P | head -1` ended in a BrokenPipeError traceback.
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from gcs.cli import main; sys.argv[0] = 'gcs'; "
         "import gcs.commands.check as c; c.run = lambda a: print('x' * 100000) or 0; sys.exit(main(['check', 'a', 'b']))"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
    )
    assert proc.stdout is not None
    proc.stdout.close()  # the reader is gone before anything is written
    _, err = proc.communicate(timeout=60)
    assert b"Traceback" not in err and b"BrokenPipe" not in err
    assert proc.returncode == 141


def test_fly_ctrl_c_before_the_mission_writes_no_verdict(
    single_plan: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Ctrl-C in pre-flight wrote a "VIOLATED (-inf m), tasks done: 0/0" verdict from zero samples.
    from gcs.executor import MissionExecutor

    def ctrl_c(self: MissionExecutor) -> object:
        raise KeyboardInterrupt

    monkeypatch.setattr(MissionExecutor, "_run", ctrl_c)
    record = tmp_path / "f.rrd"
    rc = main(["fly", str(SINGLE), str(single_plan), "--sim", "--no-replan", "--record", str(record)])
    assert rc == 130
    assert "no verdict" in capsys.readouterr().err
    assert not (tmp_path / "f.verdict.json").exists()
    lines = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    assert lines[-1]["type"] == "end" and "interrupted" in lines[-1]["reason"]


@pytest.mark.parametrize("value", ["nan", "-1", "inf"])
def test_upload_refuses_a_timeout_that_is_not_a_positive_number(
    value: str, single_plan: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # --timeout nan was accepted (and -1 waited no time at all).
    rc = main(["upload", str(TWO), str(single_plan), "--connect", "uav1=udpin:127.0.0.1:30997", "--timeout", value])
    assert rc == 2
    assert "--timeout" in one_error(capsys)


def test_a_second_flight_of_a_plan_never_overwrites_the_first(tmp_path: Path) -> None:
    import argparse

    from gcs.commands.fly import _flight_files

    plan = tmp_path / "two.plan.json"
    plan.write_text("{}")
    args = argparse.Namespace(plan=str(plan), record=None)
    first = _flight_files(args)
    assert first.log == tmp_path / "two.flight.jsonl"
    first.log.write_text("{}\n")
    second = _flight_files(args)
    assert second.log == tmp_path / "two.flight-2.jsonl"
    # --record DIR puts the flight inside the directory, not beside it.
    out = tmp_path / "flights"
    out.mkdir()
    inside = _flight_files(argparse.Namespace(plan=str(plan), record=str(out)))
    assert inside.recording == out / "two.flight.rrd"


@pytest.mark.parametrize(
    "argv",
    [
        ["fly", "scenarios/two_drones.yaml", "{plan}", "--sim", "--gust", "uav1:99:1,0,0:1"],
        ["fly", "scenarios/two_drones.yaml", "{plan}", "--connect", "uav1=udpin:127.0.0.1:1", "--connect", "uav1=udpin:127.0.0.1:2"],
        ["plan", "scenarios/two_drones.yaml", "-o", ""],
    ],
    ids=["gust-after-horizon", "connect-twice", "empty-output"],
)
def test_more_bad_options_are_one_line(argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gcs.cli import main

    root = Path(__file__).resolve().parents[1]
    plan = tmp_path / "two.plan.json"
    if "{plan}" in argv:
        assert main(["plan", str(root / "scenarios/two_drones.yaml"), "-o", str(plan), "-q"]) == 0
        capsys.readouterr()
    args = [str(plan) if a == "{plan}" else (str(root / a) if a.startswith("scenarios/") else a) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
