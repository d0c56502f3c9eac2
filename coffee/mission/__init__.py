"""Mission data as missions distribute it: FITS and PDS4 / PDS3 frames (:mod:`coffee.mission.images`) and
the geometry of SPICE kernels (:mod:`coffee.mission.spice`).

Its readers need the ``mission`` extra (``pip install "coffee[mission]"``: astropy, pds4-tools, pdr,
spiceypy); they import it when called, so that ``import coffee`` never does.
"""

from __future__ import annotations

from coffee.mission.images import (
    MISSION_SUFFIXES,
    MissionFrame,
    is_mission_frame,
    read_fits,
    read_mission_frame,
    read_pds3,
    read_pds4,
)
from coffee.mission.kernels import SyntheticMission, write_kernels
from coffee.mission.spice import SpiceError, SpiceGeometry

__all__ = [
    "MISSION_SUFFIXES",
    "MissionFrame",
    "SpiceError",
    "SpiceGeometry",
    "SyntheticMission",
    "is_mission_frame",
    "read_fits",
    "read_mission_frame",
    "read_pds3",
    "read_pds4",
    "write_kernels",
]
