"""Sensor-set strings used across configs, data and model: ``C``, ``L``, ``R5``, ``C+L+R5`` ...

``C`` camera, ``L`` LiDAR, ``R``/``R1``/``R3``/``R5`` radar with 1, 3 or 5 accumulated scans
(``R`` alone means ``R5``, the paper's default).
"""
from __future__ import annotations

from typing import NamedTuple

MODALITIES = ("camera", "lidar", "radar")
_TOKENS = {"C": "camera", "L": "lidar"}


class SensorSet(NamedTuple):
    """A parsed sensor string: ``modalities`` (camera, lidar, radar order) and ``radar_scans``
    (1, 3 or 5; 5 when the set has no radar)."""
    modalities: tuple
    radar_scans: int

    @property
    def radar(self) -> str | None:
        """The radar choice of the set (``"R1"`` | ``"R3"`` | ``"R5"``), None without radar."""
        return f"R{self.radar_scans}" if "radar" in self.modalities else None


def parse_sensors(spec: str) -> SensorSet:
    """``"C+L+R5"`` -> SensorSet(("camera", "lidar", "radar"), 5) (a tuple: ``mods, scans =``).
    Order is always camera, lidar, radar; the one parser of sensor strings.

    Raises ValueError naming the bad token; an empty set is an error.
    """
    found, radar_scans = set(), 5
    for tok in str(spec).replace(" ", "").upper().split("+"):
        if tok in _TOKENS:
            found.add(_TOKENS[tok])
        elif tok in ("R", "R1", "R3", "R5"):
            found.add("radar")
            radar_scans = int(tok[1:]) if len(tok) > 1 else 5
        else:
            raise ValueError(f"unknown sensor token {tok!r} in {spec!r}: use C, L, R1, R3, R5 "
                             f"joined by '+', e.g. 'C+L+R5'")
    if not found:
        raise ValueError(f"empty sensor set {spec!r}")
    return SensorSet(tuple(m for m in MODALITIES if m in found), radar_scans)
