"""Messages about input files: one line, ``FILE: field 'a.b[0]': what is wrong``, several problems
spelled out up to three, the field of a model-wide check in the path."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from endo3d.io.errors import InputError, field_error, field_path, format_validation_error, read_json_object


class _Item(BaseModel):
    model_config = ConfigDict(extra="forbid")
    normal: tuple[float, float, float]
    size: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _check(self):
        if self.normal == (0.0, 0.0, 0.0):
            raise ValueError("normal: must be a non-zero vector")
        return self


class _File(BaseModel):
    model_config = ConfigDict(extra="forbid")
    image_size: tuple[int, int]
    objects: list[_Item] = []
    name: str = "x"
    a: int = 0
    b: int = 0


def _message(data: dict) -> str:
    try:
        _File.model_validate(data)
    except ValidationError as err:
        return format_validation_error(err, "f.json", data)
    raise AssertionError("valid")


@pytest.mark.parametrize("data,expected", [
    ({"image_size": [640]}, "f.json: field 'image_size[1]': missing"),
    ({"image_size": [640, 480], "objects": [{"normal": [0, 0, 0]}]},
     "f.json: field 'objects[0].normal': must be a non-zero vector"),
    ({"image_size": [640, 480], "objects": [{"normal": [0, 0, 1], "size": -1}]},
     "f.json: field 'objects[0].size': must be greater than 0"),
    ({"image_size": [640, 480], "colour": 1}, "f.json: field 'colour': not a known field (remove it or check its spelling)"),
    ({"image_size": [640, 480], "objects": {}}, "f.json: field 'objects': must be a JSON list"),
    ({"image_size": [640, 480], "objects": [3]}, "f.json: field 'objects[0]': must be a JSON object"),
    ({"image_size": [640, 480], "objects": [{"normal": [0, 0, 1], "a b": 1}]},
     "f.json: field 'objects[0][\"a b\"]': not a known field (remove it or check its spelling)"),
])
def test_one_problem(data, expected):
    assert _message(data) == expected


def test_several_problems_are_spelled_out_up_to_three_then_counted():
    assert _message({"image_size": [640, "x"], "name": 1}) == (
        "f.json: field 'image_size[1]': must be a valid integer, unable to parse string as an integer; "
        "field 'name': must be a valid string")
    assert _message({"image_size": [640, "x"], "name": 1, "a": "x", "b": "y"}).endswith(
        "field 'a': must be a valid integer, unable to parse string as an integer; and 1 more problem")
    msg = _message({"image_size": [640, "x"], "name": 1, "a": "x", "b": "y", "c": 0})
    assert msg.count("; ") == 3 and msg.endswith("; and 2 more problems"), msg
    assert "\n" not in msg and "Field required" not in msg and "Input should be" not in msg


def test_union_members_are_not_in_the_path():
    """pydantic puts the member of a union into the location (``primitives.0.plane.normal``)."""
    from endo3d.sim.scene import SceneError, scene_from_dict

    with pytest.raises(SceneError) as e:
        scene_from_dict({"name": "s", "primitives": [{"type": "plane", "point": [0, 0, 30]}]}, "scene.json")
    assert str(e.value) == "scene.json: field 'primitives[0].normal': missing"


def test_a_union_of_types_is_one_problem():
    class Q(BaseModel):
        quality: dict[str, float | int | str] = {}

    data = {"quality": {"rms": [1]}}
    with pytest.raises(ValidationError) as e:
        Q.model_validate(data)
    assert format_validation_error(e.value, "q.json", data) == (
        "q.json: field 'quality.rms': must be a valid number, a valid integer or a valid string")


def test_field_helpers():
    assert field_path(("stripes", 0, "surface", "normal")) == "stripes[0].surface.normal"
    assert field_path(("quality", "a\nb")) == 'quality["a\\nb"]'
    assert field_error("s.json", "stripes[0].surface", "normal: must be a finite non-zero vector") == (
        "s.json: field 'stripes[0].surface.normal': must be a finite non-zero vector")
    assert field_error("s.json", "", "a plain\nmessage") == "s.json: a plain message"


@pytest.mark.parametrize("text,words", [
    ('{"a": NaN}', "field 'a': must be a finite number, got NaN"),
    ('{"a": [1, -Infinity]}', "field 'a[1]': must be a finite number, got an infinite number"),
    ('{"a": {"b": 1e999}}', "field 'a.b': must be a finite number"),
    ('{"a": [0, 1e300]}', "field 'a[1]': must be within -1e+15 to 1e+15, got 1e+300"),
    ('{"a": ' + "9" * 30 + "}", "field 'a': must be within -1e+15 to 1e+15, got an integer of 30 digits"),
    ('{"a": ' + "1" * 5000 + "}", "not valid JSON (Exceeds the limit (4300 digits) for integer string conversion"),
    ("[" * 100_000 + "]" * 100_000, "not valid JSON (nested too deeply)"),
    ("[1, 2]", "must hold a JSON object"),
    ("{", "not valid JSON (Expecting property name"),
])
def test_json_that_python_reads_but_a_file_must_not_hold(tmp_path, text, words):
    p = tmp_path / "x.json"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_json_object(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: {words}") and "\n" not in msg, msg


def test_numbers_that_pydantic_reads_from_strings_are_checked_too():
    """pydantic turns "nan" and "1e300" into floats; the model's checks must not overflow on them."""
    from endo3d.sim.scene import SceneError, scene_from_dict

    with pytest.raises(SceneError, match=r"^s.json: field 'primitives\[0\].normal\[0\]': must be within"):
        scene_from_dict({"name": "x", "primitives": [{"type": "plane", "point": [0, 0, 30],
                                                      "normal": ["1e300", "1e300", "1e300"]}]}, "s.json")
    with pytest.raises(SceneError, match=r"^s.json: field 'primitives\[0\].point\[1\]': must be a finite number, got NaN"):
        scene_from_dict({"name": "x", "primitives": [{"type": "plane", "point": [0, "nan", 30],
                                                      "normal": [0, 0, 1]}]}, "s.json")


def test_unreadable_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(InputError, match=r"x.json: not valid JSON \(not UTF-8 text: invalid start byte at byte 7\)"):
        read_json_object(p)
    with pytest.raises(InputError, match="is a folder"):
        read_json_object(tmp_path)
    with pytest.raises(InputError, match="cannot read the file"):
        read_json_object(tmp_path / ("x" * 300 + ".json"))
