"""SUMO vehicle classes (vClass) -> the perception model's classes (``types.CLASSES``).

The main road-user classes map as the paper's classes suggest; the remaining SUMO road classes
map to the class of the closest size and behaviour (documented in ``VCLASS_TO_CLASS``).
Classes that never share a road with the ego (ships, aircraft, drones, containers) are not
mapped and raise ``ValueError``, so a mis-configured scenario is noticed instead of guessed.
Pure Python, no libsumo.
"""

from __future__ import annotations

import numpy as np

from sumo_uasmpc.types import CLASSES

#: SUMO vClass -> our class. Persons (SUMO's ``pedestrian`` vClass) and ``wheelchair`` are
#: pedestrians; rail-bound road vehicles (tram, ...) are as large as buses; ``scooter``
#: (SUMO's micro-mobility class) rides like a bicycle; special-purpose cars are cars.
VCLASS_TO_CLASS: dict[str, str] = {
    # cars
    "passenger": "car", "private": "car", "taxi": "car", "evehicle": "car",
    "emergency": "car", "delivery": "car", "authority": "car", "army": "car", "vip": "car",
    "hov": "car", "custom1": "car", "custom2": "car", "ignoring": "car",
    # trucks
    "truck": "truck", "trailer": "truck",
    # buses and bus-sized guided vehicles
    "bus": "bus", "coach": "bus", "tram": "bus", "rail_urban": "bus", "rail": "bus",
    "rail_electric": "bus", "rail_fast": "bus", "subway": "bus", "cable_car": "bus",
    # powered two-wheelers
    "motorcycle": "motorcycle", "moped": "motorcycle",
    # bicycles
    "bicycle": "bicycle", "scooter": "bicycle",
    # persons
    "pedestrian": "pedestrian", "wheelchair": "pedestrian",
}

assert set(VCLASS_TO_CLASS.values()) <= set(CLASSES)


def class_of(vclass: str) -> str:
    """Our class (one of ``CLASSES``) for a SUMO vClass string; ``ValueError`` if unmapped."""
    try:
        return VCLASS_TO_CLASS[vclass]
    except KeyError:
        raise ValueError(
            f"SUMO vClass {vclass!r} has no class in {CLASSES}; known: {sorted(VCLASS_TO_CLASS)}"
        ) from None


def class_index(cls: str) -> int:
    """Index of ``cls`` in ``CLASSES`` (the position in class-probability vectors)."""
    try:
        return CLASSES.index(cls)
    except ValueError:
        raise ValueError(f"unknown class {cls!r}, expected one of {CLASSES}") from None


def one_hot(cls: str) -> np.ndarray:
    """(C,) one-hot class-probability vector for ``cls``, C = len(CLASSES)."""
    vec = np.zeros(len(CLASSES))
    vec[class_index(cls)] = 1.0
    return vec
