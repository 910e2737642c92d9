"""The one place where SUMO's angle and position conventions are converted to ours.

SUMO reports an angle in *navigational degrees*: 0 = north (+y), clockwise positive, in
[0, 360). Everything else in sumo_uasmpc uses *math radians*: 0 = east (+x), counter-clockwise
positive, wrapped to [-pi, pi). So ``heading = radians(90 - angle)``.

SUMO places a vehicle (and a person) by the centre of its *front bumper*; our types use the
geometric centre of the footprint. The two differ by half the length along the heading.

Pure numpy, no libsumo: safe to import anywhere.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(rad: float) -> float:
    """``rad`` [rad] wrapped to [-pi, pi)."""
    return float((rad + math.pi) % (2.0 * math.pi) - math.pi)


def sumo_angle_to_heading(angle_deg: float) -> float:
    """SUMO navigational angle [deg, 0 = north, clockwise] -> heading [rad, 0 = east, CCW],
    wrapped to [-pi, pi)."""
    return wrap_angle(math.radians(90.0 - angle_deg))


def heading_to_sumo_angle(heading: float) -> float:
    """Heading [rad, 0 = east, CCW] -> SUMO navigational angle [deg] in [0, 360)."""
    deg = (90.0 - math.degrees(heading)) % 360.0
    # (-1e-15) % 360 gives 360.0 in floating point; keep the half-open range.
    return 0.0 if deg >= 360.0 else float(deg)


def unit_vector(heading: float) -> np.ndarray:
    """(2,) unit vector along ``heading`` [rad]."""
    return np.array([math.cos(heading), math.sin(heading)])


def front_to_centre(front: np.ndarray, heading: float, length: float) -> np.ndarray:
    """Footprint centre (2,) [m] from SUMO's front-bumper position (2,) [m], heading [rad]
    and length [m]."""
    return np.asarray(front, dtype=float)[:2] - 0.5 * length * unit_vector(heading)


def centre_to_front(centre: np.ndarray, heading: float, length: float) -> np.ndarray:
    """SUMO's front-bumper position (2,) [m] from the footprint centre (2,) [m], heading [rad]
    and length [m]."""
    return np.asarray(centre, dtype=float)[:2] + 0.5 * length * unit_vector(heading)
