"""Deterministic XML for the scenario files: serialisation and number formatting.

Every SUMO input the generator writes (plain node/edge/connection XML, route files, ``.sumocfg``)
is an ``xml.etree`` tree turned into bytes here, so the same tree always gives the same bytes:
attributes in insertion order, 4-space indentation, a UTF-8 declaration, a trailing newline, and
numbers without float noise.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

__all__ = ["comment_root", "fmt", "xml_bytes"]


def xml_bytes(root: ET.Element) -> bytes:
    """Serialise an element tree deterministically (indents ``root`` in place)."""
    ET.indent(root, space="    ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def fmt(value: float) -> str:
    """A number for XML without float noise: two decimals, trailing zeros removed (``13.89``,
    ``200``, ``0.5``); ``-0`` becomes ``0``."""
    text = f"{value:.2f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def comment_root(tag: str, comment: str) -> ET.Element:
    """A root element ``<tag>`` whose first child is the comment `` comment `` (what the file is)."""
    root = ET.Element(tag)
    root.append(ET.Comment(f" {comment} "))
    return root
