"""The one table of background vehicle and person types, and the class mixes drawn from it.

Each class of ``sumo_uasmpc.types.CLASSES`` has one SUMO vType whose id is the class name (so
the bridge's class of a vehicle is its vType's vClass mapped by ``sumo.classes``). The values
are SUMO Krauss parameters: sizes [m], accel/decel/emergencyDecel [m/s^2], maxSpeed [m/s],
sigma (driver imperfection, 0..1). Every route file of the project takes its types from here;
a caller that needs other behaviour (the training datasets) overrides attributes of these rows
instead of keeping a table of its own.

Mixes are shares of vehicles per class (summing to 1). Heavy vehicles (trucks, buses) only
drive the major road's through movements: a turning 12 m vehicle's tail is still in the
conflict area when the foe enters, and SUMO's junction model then produces background-
background contacts (cf. eclipse-sumo/sumo#8952) and minor-road gridlock, which would pollute
the ego's metrics. No bicycles on the motorway (its edges do not allow them).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Iterable, Mapping

from sumo_uasmpc.scenarios.xmlfiles import fmt
from sumo_uasmpc.types import CLASSES

__all__ = ["MIXES", "USER_NETWORK_MIX", "VEHICLE_CLASSES", "VTYPES", "add_vtypes", "vtype_attributes"]

#: Vehicle classes: vClass, length, width, minGap [m], accel, decel, emergencyDecel [m/s^2],
#: maxSpeed [m/s], sigma, guiShape (None: SUMO's default), color.
_VEHICLE_ROWS: dict[str, tuple] = {
    "car": ("passenger", 4.5, 1.8, 2.5, 2.6, 4.5, 9, 50, 0.5, None, "yellow"),
    "truck": ("truck", 12, 2.5, 3, 1.3, 4, 7, 25, 0.5, "truck", "blue"),
    "bus": ("bus", 12, 2.5, 3, 1.2, 4, 7, 22, 0.5, "bus", "green"),
    "motorcycle": ("motorcycle", 2.2, 0.9, 2, 4, 7, 10, 40, 0.5, "motorcycle", "red"),
    "bicycle": ("bicycle", 1.8, 0.65, 0.5, 1.2, 3, 7, 5.5, 0.5, "bicycle", "magenta"),
}
_VEHICLE_COLUMNS = ("vClass", "length", "width", "minGap", "accel", "decel", "emergencyDecel", "maxSpeed", "sigma",
                    "guiShape", "color")


def _attributes(columns: tuple[str, ...], row: tuple) -> dict[str, str]:
    """vType attributes from a table row: numbers as ``xmlfiles.fmt`` writes them, None left out."""
    return {k: (fmt(v) if isinstance(v, (int, float)) else v) for k, v in zip(columns, row) if v is not None}


#: class -> vType attributes (the id is the class name).
VTYPES: Mapping[str, Mapping[str, str]] = {
    **{cls: _attributes(_VEHICLE_COLUMNS, row) for cls, row in _VEHICLE_ROWS.items()},
    # a walking adult's footprint [m]; maxSpeed is the walking speed [m/s]
    "pedestrian": _attributes(("vClass", "length", "width", "minGap", "maxSpeed", "color"),
                              ("pedestrian", 0.3, 0.5, 0.25, 1.3, "cyan")),
}
#: The classes that are vehicles (everything but the pedestrian), in table order.
VEHICLE_CLASSES: tuple[str, ...] = tuple(c for c in VTYPES if c != "pedestrian")

#: Class mixes of generated scenarios, by movement kind: ``through`` (the major road's through
#: movements, where heavy vehicles drive), ``light`` (every other urban movement), ``motorway``
#: (the main line), ``ramp`` (the on-ramp).
MIXES: Mapping[str, Mapping[str, float]] = {
    "through": {"car": 0.70, "truck": 0.10, "bus": 0.06, "motorcycle": 0.08, "bicycle": 0.06},
    "light": {"car": 0.86, "motorcycle": 0.08, "bicycle": 0.06},
    "motorway": {"car": 0.80, "truck": 0.13, "bus": 0.03, "motorcycle": 0.04},
    "ramp": {"car": 0.95, "motorcycle": 0.05},
}
#: The mix of random traffic on a user network (randomTrips cannot tell through movements from
#: turns, so only cars and trucks, which every road for cars allows).
USER_NETWORK_MIX: Mapping[str, float] = {"car": 0.9, "truck": 0.1}

assert set(VTYPES) == set(CLASSES), "one vType per perception class"
for _mix in (*MIXES.values(), USER_NETWORK_MIX):
    assert set(_mix) <= set(VEHICLE_CLASSES) and abs(sum(_mix.values()) - 1.0) < 1e-9, _mix


def vtype_attributes(cls: str) -> dict[str, str]:
    """The ``<vType>`` attributes of class ``cls``, id first (a new dict: callers may extend it).
    KeyError for a class that is not in :data:`VTYPES`."""
    return {"id": cls, **VTYPES[cls]}


def add_vtypes(parent: ET.Element, classes: Iterable[str]) -> None:
    """Append a ``<vType>`` for each of ``classes`` (in the given order) to ``parent``."""
    for cls in classes:
        ET.SubElement(parent, "vType", vtype_attributes(cls))
