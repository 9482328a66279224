"""Taught paths on disk: JSON and the paper's XML round-trip; malformed files are refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from local_site.teaching.program_io import (
    ProgramFileError,
    SavedPath,
    dumps_json,
    dumps_xml,
    export_xml,
    import_xml,
    load_json,
    loads_json,
    loads_xml,
    save_json,
)

# seed 001 Fig. 11, first point verbatim
PAPER_POINT = """
  <point>
    <position>
      <x>0.626423</x>
      <y>0.133727</y>
      <z>0.165477</z>
    </position>
    <orientation>
      <qw>-0.012652</qw>
      <qx>0.431545</qx>
      <qy>0.899083</qy>
      <qz>0.0725147</qz>
    </orientation>
  </point>"""
PAPER_XML = f'<?xml version="1.0" encoding="UTF-8"?>\n<trajectory>{PAPER_POINT}\n</trajectory>\n'


def sample_path(n: int = 5, seed: int = 0) -> SavedPath:
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4))
    return SavedPath(
        rng.uniform(-0.5, 0.5, (n, 3)),
        quats / np.linalg.norm(quats, axis=1, keepdims=True),
        speed_scale=1.5,
        metadata={"operator": "ada", "cameras": 3, "fused": True},
    )


def test_json_round_trip_is_exact(tmp_path: Path) -> None:
    path = sample_path()
    save_json(tmp_path / "p.json", path)
    back = load_json(tmp_path / "p.json")
    np.testing.assert_array_equal(back.positions_m, path.positions_m)
    np.testing.assert_allclose(back.quats_wxyz, path.quats_wxyz, rtol=0, atol=1e-15)
    assert back.speed_scale == 1.5 and back.metadata == path.metadata


def test_xml_round_trip(tmp_path: Path) -> None:
    path = sample_path(7, seed=3)
    export_xml(tmp_path / "p.xml", path)
    back = import_xml(tmp_path / "p.xml")
    np.testing.assert_array_equal(back.positions_m, path.positions_m)
    np.testing.assert_allclose(back.quats_wxyz, path.quats_wxyz, rtol=0, atol=1e-15)


def test_the_papers_file_reads_and_our_output_has_its_shape() -> None:
    path = loads_xml(PAPER_XML)
    np.testing.assert_allclose(path.positions_m, [[0.626423, 0.133727, 0.165477]])
    np.testing.assert_allclose(path.quats_wxyz[0], np.array([-0.012652, 0.431545, 0.899083, 0.0725147]), atol=1e-5)
    text = dumps_xml(path)
    assert text.startswith('<?xml version="1.0" encoding="UTF-8"?>\n<trajectory>\n  <point>\n    <position>\n')
    assert text.count("\n") == 3 + 13 * len(path.positions_m)  # 13 lines per point: 5 points = 68 lines


def test_the_papers_truncated_second_point_is_refused() -> None:
    # Fig. 11's second point shows only <qw>: a file like that is missing fields
    truncated = PAPER_XML.replace(
        "</trajectory>",
        """<point><position><x>0.777504</x><y>-0.0243896</y>
        <z>0.155479</z></position><orientation><qw>0.0173936</qw></orientation></point></trajectory>""",
    )
    with pytest.raises(ProgramFileError, match=r"point 1 <orientation>.*qx"):
        loads_xml(truncated)


BAD_XML = {
    "nan": PAPER_XML.replace("0.626423", "nan"),
    "inf": PAPER_XML.replace("0.133727", "-inf"),
    "text": PAPER_XML.replace("0.133727", "0.13 m"),
    "empty": PAPER_XML.replace("0.133727", ""),
    "missing z": PAPER_XML.replace("<z>0.165477</z>", ""),
    "duplicate x": PAPER_XML.replace("<y>", "<x>1</x><y>"),
    "unknown element": PAPER_XML.replace("</orientation>", "</orientation><speed>1</speed>"),
    "nested number": PAPER_XML.replace("0.626423", "0.6<b>2</b>"),
    "wrong root": PAPER_XML.replace("trajectory>", "path>"),
    "not xml": PAPER_XML[:-30],
    "no points": '<?xml version="1.0"?><trajectory></trajectory>',
    "not unit": PAPER_XML.replace("<qw>-0.012652", "<qw>0.5"),
    "doctype": '<?xml version="1.0"?><!DOCTYPE trajectory [<!ENTITY a "aaaa">]>'
    + PAPER_XML.split("?>", 1)[1].replace("0.626423", "&a;"),
    "billion laughs": '<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol">'
    '<!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">]>'
    "<trajectory>&lol2;</trajectory>",
    "external entity": '<?xml version="1.0"?><!DOCTYPE t [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
    "<trajectory>&x;</trajectory>",
    "entity without doctype": PAPER_XML.replace("0.626423", "&unknown;"),
}


@pytest.mark.parametrize("name", sorted(BAD_XML))
def test_malformed_xml_is_refused(name: str) -> None:
    with pytest.raises(ProgramFileError):
        loads_xml(BAD_XML[name])


def good_doc() -> dict:
    return json.loads(dumps_json(sample_path(2)))


def mutate(change) -> str:
    doc = good_doc()
    change(doc)
    return json.dumps(doc)


GOOD_JSON = dumps_json(sample_path(2))
FIRST_NUMBER = repr(sample_path(2).positions_m[0, 0].item())
BAD_JSON = {
    "nan literal": GOOD_JSON.replace(FIRST_NUMBER, "NaN", 1),
    "infinity literal": GOOD_JSON.replace(FIRST_NUMBER, "-Infinity", 1),
    "not json": "{points: []}",
    "not an object": "[]",
    "wrong schema": mutate(lambda d: d.update(schema="farside.other")),
    "future version": mutate(lambda d: d.update(version=2)),
    "bool version": mutate(lambda d: d.update(version=True)),
    "missing points": mutate(lambda d: d.pop("points")),
    "extra key": mutate(lambda d: d.update(extra=1)),
    "no points": mutate(lambda d: d.update(points=[])),
    "short position": mutate(lambda d: d["points"][0].update(position_m=[0.1, 0.2])),
    "string number": mutate(lambda d: d["points"][0].update(position_m=[0.1, "0.2", 0.3])),
    "bool number": mutate(lambda d: d["points"][1].update(quat_wxyz=[True, 0, 0, 0])),
    "missing quat": mutate(lambda d: d["points"][1].pop("quat_wxyz")),
    "zero quat": mutate(lambda d: d["points"][1].update(quat_wxyz=[0, 0, 0, 0])),
    "bad speed": mutate(lambda d: d.update(speed_scale=-1)),
    "bad metadata": mutate(lambda d: d.update(metadata={"a": [1, 2]})),
}


@pytest.mark.parametrize("name", sorted(BAD_JSON))
def test_malformed_json_is_refused(name: str) -> None:
    with pytest.raises(ProgramFileError):
        loads_json(BAD_JSON[name])


def test_file_errors_are_program_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ProgramFileError, match="cannot read"):
        load_json(tmp_path / "missing.json")
    (tmp_path / "latin1.json").write_bytes(b"\xff\xfe")
    with pytest.raises(ProgramFileError):
        load_json(tmp_path / "latin1.json")
    with pytest.raises(ProgramFileError, match="cannot write"):
        save_json(tmp_path / "no" / "such" / "dir.json", sample_path())


def test_saved_path_validates_its_own_arrays() -> None:
    with pytest.raises(ProgramFileError):
        SavedPath(np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (3, 1)))
    with pytest.raises(ProgramFileError):
        SavedPath(np.full((1, 3), np.nan), np.array([[1.0, 0, 0, 0]]))
