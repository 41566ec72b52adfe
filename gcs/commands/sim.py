"""``gcs sim SCENARIO.yaml``: run the simulated fleet in real time until Ctrl-C or SIGTERM.

Both stop it the same way: one line on stderr, every socket closed, exit 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

from gcs.scenario_file import load_scenario
from gcs.sim_vehicles import sim_vehicle_specs
from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.signing import SigningConfig, SigningKeyError
from mavlink_bridge.sim.fleet import (
    DEFAULT_BASE_PORT,
    DEFAULT_GCS_PORT,
    DEFAULT_LOCAL_BASE_PORT,
    SimError,
    SimFleet,
)
from mavlink_bridge.sim.vehicle import AirframeModel
from planning.errors import ScenarioError
from planning.scenario import Autopilot

HELP = "Simulate the scenario's fleet over MAVLink/UDP (PX4 SITL ports) at each vehicle's home until Ctrl-C."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument(
        "--autopilot", choices=[a.value for a in Autopilot], default=None,
        help="firmware to simulate for every vehicle (default: each vehicle's mavlink.autopilot)",
    )
    parser.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                        help=f"vehicle i sends to UDP base-port+i (default {DEFAULT_BASE_PORT})")
    parser.add_argument("--gcs-port", type=int, default=DEFAULT_GCS_PORT,
                        help=f"every vehicle also sends here; 0 to disable (default {DEFAULT_GCS_PORT})")
    parser.add_argument("--local-base-port", type=int, default=DEFAULT_LOCAL_BASE_PORT,
                        help=f"vehicle i binds UDP local-base-port+i (default {DEFAULT_LOCAL_BASE_PORT})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fault model")
    parser.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes, raw or hex): sign every frame, drop unsigned ones")
    parser.add_argument("--airframe", choices=[a.value for a in AirframeModel], default=AirframeModel.DEFAULT.value,
                        help="physics: our point mass (default) or PX4 SIH's quadrotor, drag SIH_KDV/SIH_MASS (PX4 only)")


_STOP_SIGNALS = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


@contextmanager
def _stop_on_signals(waiter: threading.Event, received: list[str]) -> Iterator[None]:
    """While inside, SIGINT/SIGTERM set ``waiter`` (and name themselves in ``received``).

    Signal handlers can only be installed from the main thread; elsewhere
    (tests running the command in a thread) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if not received:
            received.append(_STOP_SIGNALS.get(signal.Signals(signum), str(signum)))
        waiter.set()

    previous: dict[signal.Signals, Callable[[int, FrameType | None], object] | int | None] = {}
    for sig in _STOP_SIGNALS:
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run until Ctrl-C or SIGTERM (or until ``stop`` is set, for tests)."""
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"gcs sim: {exc.one_line()}", file=sys.stderr)
        return 2
    for name, port in (("--base-port", args.base_port), ("--local-base-port", args.local_base_port)):
        if not 1 <= port <= 65535 - len(scenario.vehicles):
            print(f"gcs sim: {name} {port} is not a usable UDP port", file=sys.stderr)
            return 2
    autopilot = Autopilot(args.autopilot) if args.autopilot else None
    signing = None
    if args.signing_key:
        try:
            signing = SigningConfig.from_key_file(args.signing_key)
        except SigningKeyError as exc:
            print(f"gcs sim: --signing-key: {exc}", file=sys.stderr)
            return 2
    try:
        specs = sim_vehicle_specs(scenario, autopilot, AirframeModel(args.airframe))
    except ValueError as exc:
        print(f"gcs sim: --airframe {args.airframe}: {exc}", file=sys.stderr)
        return 2
    fleet = SimFleet(
        specs, MonotonicClock(), base_port=args.base_port,
        gcs_port=args.gcs_port or None, local_base_port=args.local_base_port, seed=args.seed, signing=signing,
    )
    waiter = stop or threading.Event()
    received: list[str] = []
    with _stop_on_signals(waiter, received):
        try:
            fleet.start(background=True)
        except SimError as exc:
            print(f"gcs sim: {exc}", file=sys.stderr)
            return 2
        try:
            for ep, spec in zip(fleet.endpoints(), fleet.specs, strict=True):
                remote = ", ".join(f"127.0.0.1:{p}" for p in ep.remote_ports)
                print(
                    f"{ep.name}: system id {ep.system_id} ({spec.autopilot.value}), "
                    f"listening on 127.0.0.1:{ep.local_port}, sending to {remote}",
                    flush=True,
                )
            print("gcs sim: running; Ctrl-C or SIGTERM to stop", flush=True)
            while not waiter.wait(0.5):
                pass
        except KeyboardInterrupt:  # a Ctrl-C outside the main thread's handler
            received.append("Ctrl-C")
        finally:
            fleet.stop()
    if received:
        print(f"gcs sim: stopped ({received[0]})", file=sys.stderr, flush=True)
    return 0
