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

from sumo_uasmpc.types import CLASSES

__all__ = ["MIXES", "USER_NETWORK_MIX", "VEHICLE_CLASSES", "VTYPES", "add_vtypes", "vtype_attributes"]

#: class -> vType attributes (the id is the class name).
VTYPES: Mapping[str, Mapping[str, str]] = {
    "car": {"vClass": "passenger", "length": "4.5", "width": "1.8", "minGap": "2.5",
            "accel": "2.6", "decel": "4.5", "emergencyDecel": "9", "maxSpeed": "50", "sigma": "0.5",
            "color": "yellow"},
    "truck": {"vClass": "truck", "length": "12", "width": "2.5", "minGap": "3",
              "accel": "1.3", "decel": "4", "emergencyDecel": "7", "maxSpeed": "25", "sigma": "0.5",
              "guiShape": "truck", "color": "blue"},
    "bus": {"vClass": "bus", "length": "12", "width": "2.5", "minGap": "3",
            "accel": "1.2", "decel": "4", "emergencyDecel": "7", "maxSpeed": "22", "sigma": "0.5",
            "guiShape": "bus", "color": "green"},
    "motorcycle": {"vClass": "motorcycle", "length": "2.2", "width": "0.9", "minGap": "2",
                   "accel": "4", "decel": "7", "emergencyDecel": "10", "maxSpeed": "40", "sigma": "0.5",
                   "guiShape": "motorcycle", "color": "red"},
    "bicycle": {"vClass": "bicycle", "length": "1.8", "width": "0.65", "minGap": "0.5",
                "accel": "1.2", "decel": "3", "emergencyDecel": "7", "maxSpeed": "5.5", "sigma": "0.5",
                "guiShape": "bicycle", "color": "magenta"},
    # a walking adult's footprint; maxSpeed is the walking speed
    "pedestrian": {"vClass": "pedestrian", "length": "0.3", "width": "0.5", "minGap": "0.25",
                   "maxSpeed": "1.3", "color": "cyan"},
}  # fmt: skip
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
