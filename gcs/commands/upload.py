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
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from gcs.commands.connect import add_connect_arguments, add_estimate_timeout, vehicle_urls
from gcs.inputs import input_error_line, refuse
from gcs.mission_files import missions_for
from gcs.missions import VehicleMission
from gcs.plan_file import read_plan
from gcs.scenario_file import load_scenario
from mavlink_bridge.autopilots import AutopilotProfile
from mavlink_bridge.clock import Clock
from mavlink_bridge.mission_items import MissionEnd
from planning.errors import PlanFormatError, PlanningError, ScenarioError
from planning.scenario import Scenario

HELP = "Upload every vehicle's mission, read it back and compare; --start arms and starts all together."

MAV_CMD_MISSION_START = 300


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("plan", help="plan JSON file (stl-fleet-plan/1)")
    add_connect_arguments(parser)
    parser.add_argument("--start", action="store_true", help="arm and start all missions together")
    parser.add_argument("--tolerance", type=float, default=0.3,
                        help="max distance of the waypoint path from the plan [m] (default 0.3)")
    parser.add_argument("--end", choices=[e.value for e in MissionEnd], default="land",
                        help="land at home (default) or return to launch")
    parser.add_argument("--timeout", type=float, default=10.0, help="heartbeat wait per vehicle [s]")
    add_estimate_timeout(parser, "with --start: wait")
    parser.add_argument("--arm-timeout", type=float, default=15.0, metavar="S",
                        help="with --start: keep retrying an arm TEMPORARILY_REJECTED for this long [s] "
                             "(PX4 refuses until its link check has seen our heartbeat)")


@dataclass(frozen=True)
class _Target:
    name: str
    url: str
    system_id: int


def _targets(args: argparse.Namespace, scenario: Scenario, missions: Mapping[str, VehicleMission]) -> list[_Target]:
    urls = vehicle_urls(args, scenario, missions)
    return [_Target(n, urls[n], scenario.vehicle(n).mavlink.system_id) for n in missions]


def _describe(name: str, m: VehicleMission) -> str:
    f = m.fidelity
    return (f"{name} ({m.autopilot.value}): {len(m.items)} items, {f.n_waypoints} waypoints, path within "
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


def _flies_alone(link: Any, profile: AutopilotProfile) -> tuple[bool | None, str]:
    """Whether the vehicle's GCS failsafe lets an AUTO mission fly on once our heartbeats stop.

    PX4: NAV_DLL_ACT 0 (no data-link-loss action). ArduCopter: FS_GCS_ENABLE 0,
    or FS_OPTIONS bit 1 (continue in AUTO on GCS failsafe). None: could not read.
    (The parameters are the profile's ``failsafe``.)
    """
    fs = profile.failsafe
    names = [fs.gcs_loss_param] + ([fs.gcs_loss_options_param] if fs.gcs_loss_options_param else [])
    values = [link.read_param(n) for n in names]
    if any(v is None for v in values):
        return None, f"{'/'.join(names)} unreadable"
    return fs.mission_flies_alone(*values), ", ".join(f"{n} {int(v)}" for n, v in zip(names, values, strict=True))


def _wait_estimates(links: Mapping[str, Any], timeout_s: float) -> list[str]:
    """Wait until every vehicle's position estimate is valid; the ones that are not, with why."""
    import time

    for link in links.values():
        for msg_id, hz in ((32, 5.0), (33, 5.0), (24, 2.0), (193, 2.0) if link.autopilot.value == "ardupilot" else (230, 2.0)):
            try:
                link.request_message_interval(msg_id, hz)
            except Exception:  # rates are a wish
                pass
    t0 = time.monotonic()
    next_line = t0 + 5.0
    while True:
        waiting = {n: link.telemetry().estimate_problem(need_global=True) for n, link in links.items()}
        waiting = {n: p for n, p in waiting.items() if p}
        now = time.monotonic()
        if not waiting or now - t0 >= timeout_s:
            return [f"{n}: no valid position estimate within {timeout_s:g} s ({p})" for n, p in waiting.items()]
        if now >= next_line:
            print("waiting for a valid position estimate: " + "; ".join(f"{n} ({p})" for n, p in waiting.items())
                  + f"; {now - t0:.0f} of {timeout_s:g} s", flush=True)
            next_line += 5.0
        time.sleep(0.2)


def _arm(link: Any, timeout_s: float) -> Any:
    """Arm, retrying TEMPORARILY_REJECTED (PX4 before its link check saw us) for up to ``timeout_s``."""
    import time

    from mavlink_bridge.link import CommandStatus

    t0 = time.monotonic()
    while True:
        res = link.arm()
        if res.status is not CommandStatus.TEMPORARILY_REJECTED or time.monotonic() - t0 >= timeout_s:
            return res
        time.sleep(0.5)


def _start_all(args: argparse.Namespace, links: Mapping[str, Any], missions: Mapping[str, VehicleMission]) -> int:
    """Get every vehicle ready (valid estimate, mission mode, armed), then MISSION_START to all together.

    PX4: arm in HOLD; MISSION_START switches to AUTO.MISSION and goes.
    ArduCopter refuses to arm in AUTO (unless AUTO_OPTIONS allows it): arm in
    GUIDED, switch to AUTO on the ground, then MISSION_START. If a vehicle's
    GCS failsafe would end its mission once we are gone, we stay connected
    (heartbeating) until every vehicle has landed, and say so.
    """


    problems = _wait_estimates(links, args.estimate_timeout)
    if problems:
        for p in problems:
            refuse("upload", p)
        return refuse("upload", "no mission started")
    # Read before arming: an armed vehicle waiting on the ground may auto-disarm (PX4 COM_DISARM_PRFLT).
    alone = {name: _flies_alone(link, missions[name].profile) for name, link in links.items()}
    if not _ready_all(args, links, missions):
        return 2
    results = {name: link.command_long(MAV_CMD_MISSION_START, (0.0, 0.0)) for name, link in links.items()}
    for name, res in results.items():
        print(f"{name}: mission start {res.status.name}" + (f" ({res.reason})" if res.texts else ""))
    if not all(r.ok for r in results.values()):
        return 2
    stay = {n: why for n, (ok, why) in alone.items() if ok is not True}
    if not stay:
        print("every vehicle flies its mission on its own (" + "; ".join(f"{n}: {w}" for n, (_, w) in alone.items())
              + "); the ground station may go")
        return 0
    print("staying connected until every vehicle has landed: without our heartbeat the GCS failsafe would "
          "end the mission (" + "; ".join(f"{n}: {w}" for n, w in stay.items()) + ")", flush=True)
    return _stay_until_landed(links, missions)


def _ready_all(args: argparse.Namespace, links: Mapping[str, Any], missions: Mapping[str, VehicleMission]) -> bool:
    """Every vehicle in its mission mode (ArduCopter: armed in GUIDED first) and armed; when one
    refuses, every vehicle is told to disarm (all still on the ground) and False."""

    for name, link in links.items():
        conventions = missions[name].profile.mission
        steps = [link.set_mode(conventions.start_arm_mode)]
        if steps[-1].ok:
            steps.append(_arm(link, args.arm_timeout))
        if conventions.start_mode_after_arming is not None and steps[-1].ok:
            steps.append(link.set_mode(conventions.start_mode_after_arming))
        bad = next((r for r in steps if not r.ok), None)
        if bad is None:
            continue
        refuse("upload", f"{name}: not started: command {bad.command} {bad.describe()}")
        # Nobody starts alone: disarm every vehicle armed so far (all still on the ground).
        for other, olink in links.items():
            res = olink.disarm()
            if not res.ok and other != name:
                refuse("upload", f"{other}: could not disarm ({res.status.name}); check it")
        refuse("upload", "no mission started; every vehicle told to disarm")
        return False
    return True


def _landed(snap: Any) -> tuple[bool, str]:
    """(disarmed and on the ground, how we know) from one telemetry snapshot: a fresh disarmed
    HEARTBEAT, and EXTENDED_SYS_STATE ON_GROUND when the vehicle reports a landed state."""
    from gcs.failsafe import landed_state_on_ground

    if snap.status is None or snap.status.value.armed or not snap.is_fresh("status", 3.0):
        return False, ""
    if snap.landed_state is None:
        return True, "disarmed (no landed state reported)"
    if not landed_state_on_ground(snap, -math.inf, 3.0):
        return False, ""
    return True, "disarmed, EXTENDED_SYS_STATE ON_GROUND"


def _stay_until_landed(links: Mapping[str, Any], missions: Mapping[str, VehicleMission]) -> int:
    """Heartbeat (the links do) until every vehicle is disarmed on the ground, bounded by 3 x the longest mission + 60 s."""
    import time

    bound = max(m.fidelity.mission_duration_s for m in missions.values()) * 3 + 60.0
    t0 = time.monotonic()
    for link in links.values():  # the ACKs came before the HEARTBEATs that show it
        link.wait_for_armed(True, timeout_s=3.0)
    flying = list(links)
    while time.monotonic() - t0 < bound:
        state = {n: _landed(link.telemetry()) for n, link in links.items()}
        flying = [n for n, (done, _how) in state.items() if not done]
        if not flying:
            how = "; ".join(f"{n}: {h}" for n, (_d, h) in state.items())
            print(f"every vehicle landed and disarmed after {time.monotonic() - t0:.0f} s ({how})")
            return 0
        time.sleep(0.5)
    return refuse("upload", f"not landed and disarmed after {bound:.0f} s: {', '.join(flying)}; check them")


def run(args: argparse.Namespace) -> int:
    from mavlink_bridge.clock import MonotonicClock
    from mavlink_bridge.link import VehicleLink

    try:
        missions, targets = _missions(args)
    except (ScenarioError, PlanFormatError, PlanningError, ValueError) as exc:
        return refuse("upload", input_error_line(exc, args.scenario))
    clock = MonotonicClock()
    links: dict[str, VehicleLink] = {}
    try:
        uploaded = [_upload(args, t, missions[t.name], clock, links) for t in targets]
        if not all(uploaded):
            return 2
        if args.start:
            return _start_all(args, links, missions)
    finally:
        for link in links.values():
            link.close()
    return 0


def _missions(args: argparse.Namespace) -> tuple[dict[str, VehicleMission], list[_Target]]:
    """Every vehicle's mission and where to upload it; the options checked first (ValueError naming one)."""
    if not args.tolerance > 0:
        raise ValueError(f"--tolerance must be positive, got {args.tolerance}")
    for opt, val in (("--timeout", args.timeout), ("--estimate-timeout", args.estimate_timeout),
                     ("--arm-timeout", args.arm_timeout)):
        if not 0 < val < float("inf"):
            raise ValueError(f"{opt} must be a positive number of seconds, got {val}")
    scenario = load_scenario(args.scenario)
    plan = read_plan(args.plan)
    missions = missions_for(scenario, plan, tolerance_m=args.tolerance, end=MissionEnd(args.end),
                            plan_name=args.plan, scenario_name=args.scenario)
    return missions, _targets(args, scenario, missions)


def _upload(args: argparse.Namespace, t: _Target, m: VehicleMission, clock: Clock, links: dict[str, Any]) -> bool:
    """Connect to ``t``, upload ``m``, read it back and compare; the link goes into ``links``.
    True when verified; otherwise False, and the line says what the vehicle now holds."""
    from mavlink_bridge.link import LinkError, VehicleLink
    from mavlink_bridge.mission_client import (
        LinkTransport,
        MissionClient,
        MissionMismatch,
        MissionProtocolError,
        compare_items,
    )

    storage = m.profile.mission
    stage = "connect"
    try:
        link = VehicleLink(t.url, clock=clock, target_system=t.system_id, name=t.name, dialect=m.profile.dialect).start()
        links[t.name] = link
        link.wait_heartbeat(args.timeout)
        with LinkTransport(link) as transport:
            client = MissionClient(transport, t.system_id, link.target_component)
            stage = "upload"
            report = client.upload(m.items)
            stage = "read-back"
            diffs = compare_items(m.items, client.download(), storage=storage)
            if diffs:
                raise MissionMismatch(t.system_id, diffs)
    except MissionProtocolError as exc:
        refuse("upload", f"{t.name}: {exc} -- {_what_it_holds(stage, storage.atomic_upload)}")
        return False
    except (LinkError, OSError) as exc:
        refuse("upload", f"{t.name}: cannot reach {t.url}: {exc}")
        return False
    extra = [f"{report.resends} resends"] if report.resends else []
    if report.no_space_retries:
        extra.append(f"{report.no_space_retries} retries after a transient NO_SPACE")
    print(_describe(t.name, m) + f"; uploaded and verified ({m.profile.name} storage) in "
          f"{report.duration_s:.2f} s" + (f" ({', '.join(extra)})" if extra else ""))
    return True
