"""KITTI label and result files: fields, DontCare, scores, exact round trips, clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geometry.errors import GeometryError, KittiFormatError, ShapeError
from geometry.kitti.labels import (KittiObject, format_labels, labels_to_arrays, parse_label_line, parse_labels,
                                   read_labels, write_labels)

# Lines in KITTI's own layout (training/label_2/000008.txt style, two decimals)
KITTI_TEXT = """\
Car 0.88 3 -0.69 0.00 192.37 402.31 374.00 1.60 1.57 3.23 -2.70 1.74 3.68 -1.29
Car 0.00 1 2.04 334.85 178.94 624.50 372.04 1.57 1.50 3.68 -1.17 1.65 7.86 1.90
Cyclist 0.00 0 1.94 330.60 176.09 355.61 213.60 1.72 0.50 1.95 -12.63 1.88 34.09 1.59
DontCare -1 -1 -10 753.33 164.32 798.00 186.74 -1 -1 -1 -1000 -1000 -1000 -10
"""


def test_parse_kitti_lines() -> None:
    objs = parse_labels(KITTI_TEXT, "000008.txt")
    assert [o.type for o in objs] == ["Car", "Car", "Cyclist", "DontCare"]
    car = objs[1]
    assert car.truncated == 0.0 and car.occluded == 1 and car.alpha == 2.04
    assert car.bbox == (334.85, 178.94, 624.50, 372.04)
    assert car.dimensions == (1.57, 1.50, 3.68)  # h w l
    assert car.location == (-1.17, 1.65, 7.86) and car.rotation_y == 1.90 and car.score is None
    dc = objs[3]
    assert dc.occluded == -1 and dc.location == (-1000.0, -1000.0, -1000.0) and dc.rotation_y == -10.0


def test_result_lines_carry_a_score() -> None:
    obj = parse_label_line("Car -1 -1 -1.57 100 120 200 180 1.5 1.6 3.9 1.0 1.65 20.0 -1.5 0.937")
    assert obj.score == 0.937
    assert obj.to_line().split()[-1] == "0.937" and len(obj.to_line().split()) == 16


def test_kitti_text_round_trip() -> None:
    objs = parse_labels(KITTI_TEXT)
    assert parse_labels(format_labels(objs)) == objs


def test_exact_round_trip_of_arbitrary_floats(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    objs = []
    for i in range(50):
        v = rng.standard_normal(15) * 10.0 ** rng.integers(-8, 4, 15)
        objs.append(KittiObject(
            type=["Car", "Van", "Pedestrian", "DontCare"][i % 4], truncated=abs(v[0]) % 1, occluded=i % 4 - 1,
            alpha=v[1], bbox=tuple(v[2:6]), dimensions=tuple(v[6:9]), location=tuple(v[9:12]), rotation_y=v[12],
            score=None if i % 3 else float(v[13])))
    path = tmp_path / "000000.txt"
    write_labels(path, objs)
    back = read_labels(path)
    assert back == objs
    # bit-exact, not merely close
    for a, b in zip(back, objs):
        assert np.array(a.bbox).tobytes() == np.array(b.bbox).tobytes()
    # and writing again gives the same text
    assert format_labels(back) == path.read_text()


def test_empty_files(tmp_path: Path) -> None:
    path = tmp_path / "e.txt"
    write_labels(path, [])
    assert path.read_text() == "" and read_labels(path) == []
    assert parse_labels("\n\n") == []


def test_objects_normalise_their_fields() -> None:
    a = KittiObject("Car", np.float32(0.5), np.int64(1), np.float64(0.25), np.array([1.0, 2.0, 3.0, 4.0]),
                    [1.5, 1.6, 3.9], np.array([[1.0, 1.65, 20.0]]), np.float64(-1.5), np.float32(0.75))
    b = KittiObject("Car", 0.5, 1, 0.25, (1.0, 2.0, 3.0, 4.0), (1.5, 1.6, 3.9), (1.0, 1.65, 20.0), -1.5, 0.75)
    assert a == b and type(a.bbox[0]) is float and type(a.occluded) is int
    assert a.to_line() == b.to_line() == "Car 0.5 1 0.25 1 2 3 4 1.5 1.6 3.9 1 1.65 20 -1.5 0.75"
    with pytest.raises(ShapeError, match="bbox"):
        KittiObject("Car", 0.0, 0, 0.0, (1.0, 2.0, 3.0), (1.5, 1.6, 3.9), (1.0, 1.65, 20.0), 0.0)
    with pytest.raises(ShapeError, match="occluded"):
        KittiObject("Car", 0.0, 1.5, 0.0, (1.0, 2.0, 3.0, 4.0), (1.5, 1.6, 3.9), (1.0, 1.65, 20.0), 0.0)


def test_labels_to_arrays() -> None:
    objs = parse_labels(KITTI_TEXT)
    arr = labels_to_arrays(objs)
    assert arr["bbox"].shape == (4, 4) and arr["dimensions"].shape == (4, 3) and arr["location"].shape == (4, 3)
    np.testing.assert_array_equal(arr["occluded"], [3, 1, 0, -1])
    assert np.isnan(arr["score"]).all() and list(arr["type"]) == ["Car", "Car", "Cyclist", "DontCare"]
    empty = labels_to_arrays([])
    assert empty["bbox"].shape == (0, 4) and empty["location"].shape == (0, 3)


@pytest.mark.parametrize("bad_line, reason", [
    ("Car 0.00 0 -1.5 10 20 30 40 1.5 1.6 3.9 1 1.65", "expected 15 or 16 fields, got 13"),
    ("Car 0.00 0 -1.5 10 20 30 40 1.5 1.6 3.9 1 1.65 20 0.1 0.9 7", "expected 15 or 16 fields, got 17"),
    ("Truck2 0.00 0 -1.5 10 20 30 40 1.5 1.6 3.9 1 1.65 20 0.1", "unknown object type 'Truck2'"),
    ("Car 0.00 0 -1.5 10 20 thirty 40 1.5 1.6 3.9 1 1.65 20 0.1", "non-numeric"),
    ("Car 0.00 0 -1.5 10 20 30 40 1.5 1.6 inf 1 1.65 20 0.1", "non-finite"),
    ("Car 0.00 0.5 -1.5 10 20 30 40 1.5 1.6 3.9 1 1.65 20 0.1", "occluded must be an integer"),
])
def test_malformed_line_names_file_and_line(tmp_path: Path, bad_line: str, reason: str) -> None:
    path = tmp_path / "000042.txt"
    path.write_text(KITTI_TEXT + "\n" + bad_line + "\n")  # line 5 is blank: the bad line is line 6
    with pytest.raises(KittiFormatError) as info:
        read_labels(path)
    err = info.value
    assert err.source == str(path) and err.line == 6 and reason in err.reason
    assert str(err) == f"{path}:6: {err.reason}"
    assert isinstance(err, GeometryError) and isinstance(err, ValueError)


def test_unreadable_file_is_a_format_error(tmp_path: Path) -> None:
    with pytest.raises(KittiFormatError, match="cannot read") as info:
        read_labels(tmp_path / "missing.txt")
    assert str(tmp_path / "missing.txt") in str(info.value)
