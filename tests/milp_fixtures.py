"""Small scenarios built directly (no YAML) for the MILP, primitive and seed tests."""

from __future__ import annotations

from planning.scenario import (
    Blade,
    BladeSide,
    Box,
    MavlinkConfig,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
)


def vehicle(name: str, home: tuple[float, float, float], vmax: float = 1.0, amax: float = 1.0,
            sysid: int = 1) -> Vehicle:
    """A vehicle with equal limits on every axis."""
    return Vehicle(name, home, 0.5, (vmax,) * 3, (amax,) * 3, (2.0,) * 3, (5.0,) * 3, MavlinkConfig(sysid))


def box(name: str, center: tuple[float, float, float], half: float = 0.5) -> Box:
    """A cube of half-size ``half`` around ``center``."""
    return Box(name, tuple(c - half for c in center), tuple(c + half for c in center))  # type: ignore[arg-type]


def target(name: str, center: tuple[float, float, float], vehicles: tuple[str, ...],
           yaw: float | None = None) -> Target:
    """A 1 m target cube."""
    return Target(name, box(name, center), yaw, vehicles)


def scenario(
    vehicles: tuple[Vehicle, ...],
    targets: tuple[Target, ...] = (),
    *,
    blades: tuple[Blade, ...] = (),
    obstacles: tuple[Box, ...] = (),
    horizon: float = 20.0,
    dt: float = 0.05,
    workspace: Box | None = None,
) -> Scenario:
    """A scenario with the paper's timing except the horizon."""
    return Scenario(
        name="test",
        timing=Timing(dt, horizon, 1.0, 1.5),
        workspace=workspace or Box("workspace", (0.0, 0.0, 0.0), (20.0, 20.0, 14.0)),
        vehicles=vehicles,
        safety=Safety(1.0, 0.2),
        replan=ReplanConfig(1.0),
        obstacles=obstacles,
        targets=targets,
        blades=blades,
    )


def blade_scenario(horizon: float = 16.0) -> Scenario:
    """Two vehicles, two targets, one vertical blade with a front and a back side and a blade obstacle."""
    blade = Blade(
        "blade1", (4.0, 8.8, 9.5), (4.0, 8.8, 3.0), 2.5, 1.0, ("uav1",),
        (
            BladeSide("blade1_front", Box("blade1_front", (2.5, 5.3, 3.0), (5.5, 6.8, 9.5))),
            BladeSide("blade1_back", Box("blade1_back", (2.5, 10.8, 3.0), (5.5, 12.3, 9.5))),
        ),
    )
    uav1 = vehicle("uav1", (2.0, 4.0, 0.5), sysid=1)
    uav2 = vehicle("uav2", (6.0, 4.0, 0.5), vmax=0.7, amax=0.7, sysid=2)
    return scenario(
        (uav1, uav2),
        (target("T1", (6.5, 6.0, 2.0), ("uav2",), yaw=3.14), target("T2", (6.5, 12.0, 2.0), ("uav1", "uav2"))),
        blades=(blade,),
        obstacles=(Box("blade", (3.7, 8.5, 3.0), (4.3, 9.1, 9.5)), Box("tower", (3.5, 9.5, 0.0), (4.5, 10.5, 9.5))),
        horizon=horizon,
        workspace=Box("workspace", (0.0, 0.0, 0.0), (8.0, 20.0, 14.0)),
    )
