"""Mount <-> Grbl machine coordinates, one axis at a time (`AxisMap`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AxisMap:
    """One axis: Grbl letter, mount coordinate of machine 0 (`origin`), max travel ($13x) in mm.

    mount = machine + origin; the homed machine range [-travel, 0] is [origin - travel, origin].
    """

    letter: str
    origin: float
    travel: float

    def to_machine(self, mount_value: float) -> float:
        return mount_value - self.origin

    def to_mount(self, machine_value: float) -> float:
        return machine_value + self.origin

    @property
    def mount_range(self) -> tuple[float, float]:
        return (self.origin - self.travel, self.origin)
