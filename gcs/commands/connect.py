"""Where the vehicles are, for ``gcs fly`` and ``gcs upload``: ``--connect NAME=URL`` and ``--manifest FLEET.yaml``.

One home for the options both commands take (the vehicles' URLs and the
wait for a valid position estimate) and for resolving them into one URL per
vehicle, with a one-line ValueError naming what is wrong.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from typing import Any

from planning.scenario import Scenario


def add_connect_arguments(group: Any) -> None:
    """``--connect NAME=URL`` (repeatable) and ``--manifest FILE`` on ``group`` (a parser or argument group)."""
    group.add_argument("--connect", action="append", default=[], metavar="NAME=URL",
                       help="vehicle NAME at pymavlink URL (udpin:0.0.0.0:14540, tcp:127.0.0.1:5760, /dev/ttyACM0); "
                            "repeatable")
    group.add_argument("--manifest", help="SITL fleet manifest (sitl_configs/manifests/*.yaml) giving the URLs")


def add_estimate_timeout(parser: argparse.ArgumentParser, what: str) -> None:
    """``--estimate-timeout S``: how long ``what`` waits for each vehicle's valid position estimate [s]."""
    parser.add_argument("--estimate-timeout", type=float, default=60.0, metavar="S",
                        help=f"{what} for a valid position estimate per vehicle [s] (default 60; "
                             "a real ArduCopter needs 30-40 s after boot)")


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


def vehicle_urls(args: argparse.Namespace, scenario: Scenario, needed: Iterable[str]) -> dict[str, str]:
    """One URL per vehicle in ``needed``: the manifest's, overridden by ``--connect``; ValueError
    (a :class:`~gcs.sitl_manifest.ManifestError` for a bad manifest) naming what is wrong or missing."""
    urls: dict[str, str] = {}
    if args.manifest:
        from gcs.sitl_manifest import load_manifest

        urls.update({n: v.connect for n, v in load_manifest(args.manifest, scenario).items()})
    urls.update(parse_connect(args.connect, scenario))
    missing = [n for n in needed if n not in urls]
    if missing:
        raise ValueError(f"no connection for {', '.join(missing)} (use --connect NAME=URL or --manifest)")
    return urls


__all__ = ["add_connect_arguments", "add_estimate_timeout", "parse_connect", "vehicle_urls"]
