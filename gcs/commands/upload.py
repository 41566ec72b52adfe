"""``gcs upload SCENARIO.yaml PLAN.json --connect NAME=URL ... [--manifest M] [--start]``.

Per vehicle: connect, upload its mission, download it back, compare item by
item under the firmware's storage conventions (ArduCopter: whole-centimetre
altitudes, item 0 = home, NAV_LAND param4 returned as 1), and say what was
uploaded and how close the waypoint path is to the plan. A failure says what
the vehicle now holds: PX4 keeps its previous mission when an upload is
rejected, ArduPilot may hold part of the new one; a mission that was accepted
but reads back different is stored and would be flown. With
``--start`` every vehicle is first switched to its mission mode and armed; only
when all are ready is ``MAV_CMD_MISSION_START`` sent to each, back to back --
the common start signal.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from dataclasses import dataclass

from gcs.mission_files import missions_for
from gcs.plan_file import read_plan
from gcs.scenario_file import load_scenario
from planning.errors import PlanFormatError, PlanningError, ScenarioError
from planning.mission_items import (
    Dialect,
    MissionEnd,
    VehicleMission,
)
from planning.scenario import Scenario

HELP = "Upload every vehicle's mission, read it back and compare; --start arms and starts all together."

MAV_CMD_MISSION_START = 300


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("plan", help="plan JSON file (stl-fleet-plan/1)")
    parser.add_argument("--connect", action="append", default=[], metavar="NAME=URL",
                        help="vehicle NAME at pymavlink URL (udpin:0.0.0.0:14540, tcp:127.0.0.1:5760); repeatable")
    parser.add_argument("--manifest", help="SITL fleet manifest (sitl_configs/manifests/*.yaml) giving the URLs")
    parser.add_argument("--start", action="store_true", help="arm and start all missions together")
    parser.add_argument("--tolerance", type=float, default=0.3,
                        help="max distance of the waypoint path from the plan [m] (default 0.3)")
    parser.add_argument("--end", choices=[e.value for e in MissionEnd], default="land",
                        help="land at home (default) or return to launch")
    parser.add_argument("--timeout", type=float, default=10.0, help="heartbeat wait per vehicle [s]")


@dataclass(frozen=True)
class _Target:
    name: str
    url: str
    system_id: int


def parse_connect(values: list[str], scenario: Scenario) -> dict[str, str]:
    """``NAME=URL`` options -> {name: url}; ValueError naming the bad one."""
    out: dict[str, str] = {}
    for v in values:
        name, sep, url = v.partition("=")
        if not sep or not name or not url:
            raise ValueError(f"--connect {v!r}: expected NAME=URL")
        if name not in scenario.vehicle_names:
            raise ValueError(f"--connect {name}: no such vehicle in {scenario.name} "
                             f"(vehicles: {', '.join(scenario.vehicle_names)})")
        if name in out and out[name] != url:
            raise ValueError(f"--connect {name}: given twice ({out[name]} and {url})")
        out[name] = url
    return out


def _targets(args: argparse.Namespace, scenario: Scenario, missions: Mapping[str, VehicleMission]) -> list[_Target]:
    urls: dict[str, str] = {}
    if args.manifest:
        from gcs.sitl_manifest import load_manifest

        urls.update({n: v.connect for n, v in load_manifest(args.manifest, scenario).items()})
    urls.update(parse_connect(args.connect, scenario))
    missing = [n for n in missions if n not in urls]
    if missing:
        raise ValueError(f"no connection for {', '.join(missing)} (use --connect NAME=URL or --manifest)")
    return [_Target(n, urls[n], scenario.vehicle(n).mavlink.system_id) for n in missions]


def _describe(name: str, m: VehicleMission) -> str:
    f = m.fidelity
    return (f"{name} ({m.dialect.value}): {len(m.items)} items, {f.n_waypoints} waypoints, path within "
            f"{f.path_bound_m:.3f} m of the plan (tolerance {f.tolerance_m} m); constant-speed legs deviate "
            f"<= {f.max_time_deviation_s:.2f} s from the plan's timing, "
            f"{f.mission_duration_s:.1f} s vs {f.plan_duration_s:.1f} s planned "
            f"(stop-and-go {f.stop_and_go_duration_s:.1f} s)")


def _what_it_holds(stage: str, atomic: bool) -> str:
    """What the vehicle holds after a failure at ``stage`` (never a comforting guess)."""
    if stage == "upload":
        if atomic:
            return "the upload was not accepted; the vehicle keeps its previous mission"
        return ("the upload was not accepted, but this firmware stores items as they arrive: "
                "the vehicle may hold part of the new mission; do not start it, upload again")
    return ("the vehicle accepted and stored the new mission, but what it holds differs from what was sent "
            "(above); it would fly what it holds: fix and upload again before starting")


def run(args: argparse.Namespace) -> int:
    from mavlink_bridge.clock import MonotonicClock
    from mavlink_bridge.link import LinkError, VehicleLink
    from mavlink_bridge.mission_client import (
        ARDUPILOT_STORAGE,
        PX4_STORAGE,
        LinkTransport,
        MissionClient,
        MissionMismatch,
        MissionProtocolError,
        compare_items,
    )
    from mavlink_bridge.modes import FlightMode

    try:
        if not args.tolerance > 0:
            raise ValueError(f"--tolerance must be positive, got {args.tolerance}")
        if not 0 < args.timeout < float("inf"):
            raise ValueError(f"--timeout must be a positive number of seconds, got {args.timeout}")
        scenario = load_scenario(args.scenario)
        plan = read_plan(args.plan)
        missions = missions_for(scenario, plan, tolerance_m=args.tolerance, end=MissionEnd(args.end),
                                plan_name=args.plan, scenario_name=args.scenario)
        targets = _targets(args, scenario, missions)
    except ScenarioError as exc:
        if exc.source is None:  # raised after loading (e.g. no origin): name the file
            exc = exc.with_source(args.scenario)
        print(f"gcs upload: {exc.one_line()}", file=sys.stderr)
        return 2
    except (PlanFormatError, PlanningError, ValueError) as exc:
        print(f"gcs upload: {exc}", file=sys.stderr)
        return 2

    clock = MonotonicClock()
    links: dict[str, VehicleLink] = {}
    failed = False
    try:
        for t in targets:
            m = missions[t.name]
            try:
                link = VehicleLink(t.url, clock=clock, target_system=t.system_id, name=t.name).start()
                links[t.name] = link
                link.wait_heartbeat(args.timeout)
                storage = ARDUPILOT_STORAGE if m.dialect is Dialect.ARDUPILOT else PX4_STORAGE
                with LinkTransport(link) as transport:
                    client = MissionClient(transport, t.system_id, link.target_component)
                    stage = "upload"
                    report = client.upload(m.items)
                    stage = "read-back"
                    back = client.download()
                    diffs = compare_items(m.items, back, storage=storage)
                    if diffs:
                        raise MissionMismatch(t.system_id, diffs)
            except MissionProtocolError as exc:
                print(f"gcs upload: {t.name}: {exc} -- {_what_it_holds(stage, storage.atomic_upload)}",
                      file=sys.stderr)
                failed = True
                continue
            except (LinkError, OSError) as exc:
                print(f"gcs upload: {t.name}: cannot reach {t.url}: {exc}", file=sys.stderr)
                failed = True
                continue
            extra = [f"{report.resends} resends"] if report.resends else []
            if report.no_space_retries:
                extra.append(f"{report.no_space_retries} retries after a transient NO_SPACE")
            print(_describe(t.name, m) + f"; uploaded and verified ({storage.name} storage) in "
                  f"{report.duration_s:.2f} s" + (f" ({', '.join(extra)})" if extra else ""))
        if failed:
            return 2
        if args.start:
            # Get every vehicle armed and ready first, then start them together.
            # PX4: arm in HOLD; MISSION_START switches to AUTO.MISSION and goes.
            # ArduCopter refuses to arm in AUTO (unless AUTO_OPTIONS allows it):
            # arm in GUIDED, switch to AUTO on the ground, then MISSION_START.
            for name, link in links.items():
                ap = missions[name].dialect
                steps = ([FlightMode.HOLD] if ap is Dialect.PX4 else [FlightMode.OFFBOARD])
                results_ready = [link.set_mode(mode) for mode in steps] + [link.arm()]
                if ap is Dialect.ARDUPILOT:
                    results_ready.append(link.set_mode(FlightMode.MISSION))
                bad = next((r for r in results_ready if not r.ok), None)
                if bad is not None:
                    print(f"gcs upload: {name}: not started: command {bad.command} {bad.status.name}",
                          file=sys.stderr)
                    # Nobody starts alone: disarm every vehicle armed so far (all still on the ground).
                    for other, olink in links.items():
                        res = olink.disarm()
                        if not res.ok and other != name:
                            print(f"gcs upload: {other}: could not disarm ({res.status.name}); check it", file=sys.stderr)
                    print("gcs upload: no mission started; every vehicle told to disarm", file=sys.stderr)
                    return 2
            results = {name: link.command_long(MAV_CMD_MISSION_START, (0.0, 0.0))
                       for name, link in links.items()}
            for name, res in results.items():
                print(f"{name}: mission start {res.status.name}")
            if not all(r.ok for r in results.values()):
                return 2
    finally:
        for link in links.values():
            link.close()
    return 0
