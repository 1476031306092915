"""The live view of a large swarm: a count per state and the rows that need the operator."""

from __future__ import annotations

from rich.console import Console

from swarmctl.fly.events import FlightStatus, VehicleStatus
from swarmctl.view import MAX_ROWS, render, shown_rows


def swarm(n: int) -> FlightStatus:
    vehicles = []
    for k in range(n):
        net, sysid = ("a", k + 1) if k < n // 2 else ("b", k + 1 - n // 2)
        v = VehicleStatus(sysid, k, "px4", state="flying", network=net, error=0.01 * (k % 7))
        vehicles.append(v)
    return FlightStatus("big", phase="trajectory", vehicles=vehicles)


def text_of(status: FlightStatus) -> str:
    console = Console(width=160, record=True, file=open("/dev/null", "w"))  # noqa: SIM115
    console.print(render(status, []))
    return console.export_text()


def test_a_small_swarm_shows_every_vehicle_in_slot_order() -> None:
    status = swarm(8)
    rows, counted = shown_rows(status.vehicles)
    assert rows == status.vehicles and counted is None
    assert "a:1 " in text_of(status) and "b:4 " in text_of(status)


def test_a_large_swarm_shows_the_urgent_first_and_counts_every_state() -> None:
    status = swarm(300)
    status.vehicles[200].state = "lost"
    status.vehicles[17].state = "taken-over"
    status.vehicles[42].error = 3.5
    rows, counted = shown_rows(status.vehicles)
    assert len(rows) == MAX_ROWS
    assert [v.id for v in rows[:3]] == ["b:51", "a:18", "a:43"]
    assert (
        counted
        == f"300 vehicles: flying 298, lost 1, taken-over 1; the {MAX_ROWS} that need you first:"
    )
    text = text_of(status)
    assert counted in text and "b:51" in text
    assert text.count(" px4 ") == MAX_ROWS
