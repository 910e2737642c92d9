"""Build a SUMO network with ``netconvert`` from plain XML, reproducibly.

netconvert writes a header comment with a timestamp and the absolute paths of its inputs; the
generator replaces it with a fixed comment and runs netconvert in a private temporary folder with
relative file names, so the same sources give byte-identical ``.net.xml`` files.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import Sequence

from sumo_uasmpc.sumo.runtime import last_error_line, run_tool, sumo_binary

__all__ = ["PLAIN_OPTIONS", "netconvert_plain"]

#: Plain-XML suffix -> the netconvert option that reads it (in this order on the command line).
PLAIN_OPTIONS = {"nod": "--node-files", "edg": "--edge-files", "con": "--connection-files", "tll": "--tllogic-files"}

#: netconvert's header comment (timestamp, absolute paths, every option).
_HEADER_RE = re.compile(rb"<!-- generated on .*?-->\s*", re.DOTALL)


def netconvert_plain(name: str, sources: dict[str, bytes], options: Sequence[object] = ()) -> bytes:
    """Build a network with netconvert from plain XML and return the ``.net.xml`` bytes.

    sources: suffix ('nod', 'edg', 'con', 'tll') -> file content, written as
    ``<name>.<suffix>.xml``; options: further netconvert arguments. Always: no U-turns, the
    coordinates kept as given (no offset normalisation), corner detail 5. ValueError for an
    unknown suffix, RuntimeError if netconvert fails or its header is not recognised.
    """
    unknown = set(sources) - set(PLAIN_OPTIONS)
    if unknown:
        raise ValueError(f"unknown plain-XML kinds {sorted(unknown)}; known: {sorted(PLAIN_OPTIONS)}")
    with tempfile.TemporaryDirectory(prefix="uasmpc-netconvert-") as tmp:
        directory = Path(tmp)
        cmd: list[object] = [sumo_binary("netconvert")]
        for suffix in PLAIN_OPTIONS:  # fixed order: the command line is part of the reproducibility
            if suffix in sources:
                (directory / f"{name}.{suffix}.xml").write_bytes(sources[suffix])
                cmd += [PLAIN_OPTIONS[suffix], f"{name}.{suffix}.xml"]
        out = directory / f"{name}.net.xml"
        cmd += [
            "--output-file", out,
            "--no-turnarounds", "true",  # no U-turns: every background route is a real movement
            "--offset.disable-normalization", "true",  # keep the junction centre at (0, 0)
            "--junctions.corner-detail", "5",
            "--no-warnings", "true",
            *options,
        ]  # fmt: skip
        proc = run_tool(cmd, cwd=directory)
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"netconvert failed for {name}: {last_error_line(proc)}")
        data = out.read_bytes()
    files = " and ".join(f"{name}.{s}.xml" for s in PLAIN_OPTIONS if s in sources)
    comment = f"<!-- built by sumo_uasmpc.scenarios from {files} with netconvert -->\n"
    data, count = _HEADER_RE.subn(comment.encode(), data, count=1)
    if count != 1:  # a future SUMO changed the header: better fail than write non-reproducible files
        raise RuntimeError("netconvert output header not recognised; cannot make it reproducible")
    return data
