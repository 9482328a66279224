"""Taught paths on disk: our JSON format, and the XML of the demonstration paper.

JSON (``SCHEMA``, version ``VERSION``)::

    {"schema": "farside.taught_path", "version": 1, "speed_scale": 1.0,
     "metadata": {"operator": "...", ...},
     "points": [{"position_m": [x, y, z], "quat_wxyz": [w, x, y, z]}, ...]}

XML (seed 001 Fig. 11; metres, quaternion w first in the file as in ours)::

    <trajectory><point>
      <position><x/><y/><z/></position>
      <orientation><qw/><qx/><qy/><qz/></orientation>
    </point>...</trajectory>

Loading is strict: unknown or missing fields, wrong types, NaN/inf, non-unit quaternions,
more points than a taught path may hold, and files over ``MAX_FILE_BYTES`` (checked before
parsing) raise ``ProgramFileError`` naming the first problem. XML is parsed by expat with
a handler that refuses any DOCTYPE or ENTITY declaration: expat decodes the file first, so
no encoding (UTF-16, say) hides one, and entity-expansion attacks never start. Files are
written whole or not at all (a temporary file, then a rename).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers import expat

import numpy as np

from common.journal import write_atomic
from local_site.teaching.taught_path import MAX_POINTS

SCHEMA = "farside.taught_path"
VERSION = 1
MAX_FILE_BYTES = 1024 * 1024  # a full path of MAX_POINTS is ~60 KB in either format
QUAT_NORM_TOLERANCE = 1e-3
_POSITION_TAGS = ("x", "y", "z")
_ORIENTATION_TAGS = ("qw", "qx", "qy", "qz")


class ProgramFileError(ValueError):
    """A path file that cannot be read or written; the message says where and why."""


@dataclass(frozen=True)
class SavedPath:
    positions_m: np.ndarray  # (N, 3) in the base frame
    quats_wxyz: np.ndarray  # (N, 4), unit
    speed_scale: float = 1.0
    metadata: dict[str, str | int | float | bool] = field(default_factory=dict)

    def __post_init__(self) -> None:
        positions = np.asarray(self.positions_m, dtype=float)
        quats = np.asarray(self.quats_wxyz, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != 3 or quats.shape != (len(positions), 4):
            raise ProgramFileError(
                f"need (N, 3) positions and (N, 4) quaternions, got {positions.shape} and {quats.shape}"
            )
        if not 1 <= len(positions) <= MAX_POINTS:
            raise ProgramFileError(f"a path has 1..{MAX_POINTS} points, got {len(positions)}")
        for i, (p, q) in enumerate(zip(positions, quats)):
            _check_point(i, p, q)
        if not (
            isinstance(self.speed_scale, (int, float))
            and not isinstance(self.speed_scale, bool)
            and math.isfinite(self.speed_scale)
            and self.speed_scale > 0
        ):
            raise ProgramFileError(f"speed_scale must be a positive number, got {self.speed_scale!r}")
        object.__setattr__(self, "positions_m", positions)
        object.__setattr__(self, "quats_wxyz", quats / np.linalg.norm(quats, axis=1, keepdims=True))


def _check_point(i: int, position: np.ndarray, quat: np.ndarray) -> None:
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quat))):
        raise ProgramFileError(f"point {i}: values must be finite (no NaN or infinity)")
    if abs(float(np.linalg.norm(quat)) - 1.0) > QUAT_NORM_TOLERANCE:
        raise ProgramFileError(f"point {i}: quaternion {quat.tolist()} is not unit length")


# --- JSON ------------------------------------------------------------------------------


def dumps_json(path: SavedPath) -> str:
    doc = {
        "schema": SCHEMA,
        "version": VERSION,
        "speed_scale": float(path.speed_scale),
        "metadata": dict(path.metadata),
        "points": [
            {"position_m": p.tolist(), "quat_wxyz": q.tolist()} for p, q in zip(path.positions_m, path.quats_wxyz)
        ],
    }
    return json.dumps(doc, indent=1, allow_nan=False)


def _reject_constant(token: str) -> float:
    raise ProgramFileError(f"{token} is not allowed in a path file")


def _numbers(value: object, n: int, where: str) -> np.ndarray:
    if (
        not isinstance(value, list)
        or len(value) != n
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
    ):
        raise ProgramFileError(f"{where} must be a list of {n} numbers, got {value!r}"[:200])
    return np.array(value, dtype=float)


def loads_json(text: str) -> SavedPath:
    """Parse and validate a JSON path document."""
    if len(text) > MAX_FILE_BYTES:
        raise ProgramFileError(f"document of {len(text)} characters exceeds {MAX_FILE_BYTES}")
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ProgramFileError(f"not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise ProgramFileError("a path file is a JSON object")
    expected = {"schema", "version", "speed_scale", "metadata", "points"}
    if set(doc) != expected:
        raise ProgramFileError(f"top-level keys {sorted(doc)} are not {sorted(expected)}")
    if doc["schema"] != SCHEMA:
        raise ProgramFileError(f"schema {doc['schema']!r} is not {SCHEMA!r}")
    if doc["version"] != VERSION or isinstance(doc["version"], bool):
        raise ProgramFileError(f"version {doc['version']!r} is not supported (this reads {VERSION})")
    metadata = doc["metadata"]
    if not isinstance(metadata, dict) or any(not isinstance(v, (str, int, float, bool)) for v in metadata.values()):
        raise ProgramFileError("metadata must be an object of strings, numbers or booleans")
    points = doc["points"]
    if not isinstance(points, list):
        raise ProgramFileError("points must be a list")
    positions, quats = [], []
    for i, point in enumerate(points):
        if not isinstance(point, dict) or set(point) != {"position_m", "quat_wxyz"}:
            raise ProgramFileError(f"point {i}: needs exactly position_m and quat_wxyz")
        positions.append(_numbers(point["position_m"], 3, f"point {i}: position_m"))
        quats.append(_numbers(point["quat_wxyz"], 4, f"point {i}: quat_wxyz"))
    return SavedPath(np.array(positions).reshape(-1, 3), np.array(quats).reshape(-1, 4), doc["speed_scale"], metadata)


def save_json(file: Path, path: SavedPath) -> None:
    _write(file, dumps_json(path))


def load_json(file: Path) -> SavedPath:
    try:
        text = _read(file).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProgramFileError(f"{file} is not UTF-8 text: {exc}") from exc
    return loads_json(text)


# --- XML (seed 001 Fig. 11) ----------------------------------------------------------


def dumps_xml(path: SavedPath) -> str:
    """The paper's XML; speed_scale and metadata have no place in it and are dropped."""
    root = ET.Element("trajectory")
    for p, q in zip(path.positions_m, path.quats_wxyz):
        point = ET.SubElement(root, "point")
        for parent_tag, tags, values in (("position", _POSITION_TAGS, p), ("orientation", _ORIENTATION_TAGS, q)):
            parent = ET.SubElement(point, parent_tag)
            for tag, value in zip(tags, values):
                ET.SubElement(parent, tag).text = repr(float(value))  # repr round-trips exactly
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _children(element: ET.Element, tags: tuple[str, ...], where: str) -> list[ET.Element]:
    got = [child.tag for child in element]
    if sorted(got) != sorted(tags):
        raise ProgramFileError(f"{where}: expected elements {list(tags)}, found {got}")
    return [element.find(tag) for tag in tags]


def _float(element: ET.Element, where: str) -> float:
    if len(element):
        raise ProgramFileError(f"{where}: expected a number, found nested elements")
    text = (element.text or "").strip()
    try:
        value = float(text)
    except ValueError:
        raise ProgramFileError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ProgramFileError(f"{where}: {text!r} is not finite")
    return value


def loads_xml(data: bytes | str) -> SavedPath:
    """Parse and validate the paper's XML trajectory."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    if len(raw) > MAX_FILE_BYTES:
        raise ProgramFileError(f"file of {len(raw)} bytes exceeds {MAX_FILE_BYTES}")
    root = _parse_without_declarations(raw)
    if root.tag != "trajectory":
        raise ProgramFileError(f"root element is <{root.tag}>, expected <trajectory>")
    positions, quats = [], []
    for i, point in enumerate(root):
        if point.tag != "point":
            raise ProgramFileError(f"element {i} of <trajectory> is <{point.tag}>, expected <point>")
        position, orientation = _children(point, ("position", "orientation"), f"point {i}")
        positions.append(
            [_float(e, f"point {i} <{e.tag}>") for e in _children(position, _POSITION_TAGS, f"point {i} <position>")]
        )
        quats.append(
            [
                _float(e, f"point {i} <{e.tag}>")
                for e in _children(orientation, _ORIENTATION_TAGS, f"point {i} <orientation>")
            ]
        )
    return SavedPath(np.array(positions).reshape(-1, 3), np.array(quats).reshape(-1, 4))


def _parse_without_declarations(raw: bytes) -> ET.Element:
    """The element tree of ``raw``, built by expat; any DTD or entity declaration is refused."""

    def refuse(*_args: object) -> None:
        raise ProgramFileError("DOCTYPE / ENTITY declarations are not allowed in a trajectory file")

    parser = expat.ParserCreate()
    builder = ET.TreeBuilder()
    parser.StartDoctypeDeclHandler = refuse
    parser.EntityDeclHandler = refuse
    parser.UnparsedEntityDeclHandler = refuse
    parser.ExternalEntityRefHandler = refuse
    parser.StartElementHandler = builder.start
    parser.EndElementHandler = builder.end
    parser.CharacterDataHandler = builder.data
    try:
        parser.Parse(raw, True)
        return builder.close()
    except expat.ExpatError as exc:
        raise ProgramFileError(f"not well-formed XML: {exc}") from None
    except ValueError as exc:  # e.g. a declared multi-byte encoding without a byte-order mark
        raise ProgramFileError(f"XML in an encoding this reader refuses: {exc}") from None
    except AssertionError:  # TreeBuilder: no root element was closed
        raise ProgramFileError("not well-formed XML: no root element") from None


def is_path_file(file: Path) -> bool:
    """True if ``file`` reads as a path file of ours (JSON or XML): save may replace it."""
    try:
        (load_json if Path(file).suffix == ".json" else import_xml)(file)
    except ProgramFileError:
        return False
    return True


def export_xml(file: Path, path: SavedPath) -> None:
    _write(file, dumps_xml(path))


def import_xml(file: Path) -> SavedPath:
    return loads_xml(_read(file))


def _read(file: Path) -> bytes:
    try:
        size = Path(file).stat().st_size
        if size > MAX_FILE_BYTES:
            raise ProgramFileError(f"{file}: {size} bytes exceeds {MAX_FILE_BYTES}")
        return Path(file).read_bytes()
    except OSError as exc:
        raise ProgramFileError(f"cannot read {file}: {exc}") from exc


def _write(file: Path, text: str) -> None:
    try:
        write_atomic(Path(file), text.encode("utf-8"))  # a reader never sees half a file
    except OSError as exc:
        raise ProgramFileError(f"cannot write {file}: {exc}") from exc
