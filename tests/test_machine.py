"""Machine files: the shipped machine and one clear error per kind of bad input."""

import copy
import math
import tomllib

import numpy as np
import pytest

from hkmu import paper
from hkmu.geometry.machine import MachineFileError
from hkmu.geometry.machine_file import load_machine, machine_from_dict, reference_machine_path


@pytest.fixture()
def raw():
    return tomllib.loads(reference_machine_path().read_text())


def test_shipped_machine_is_the_paper_layout(machine):
    dims = machine.reference_dimensions()
    assert dims is not None
    assert dims["r_b"] == pytest.approx(0.14)
    assert machine.base_height == paper.BASE_HEIGHT_M
    assert machine.actuator_names == ("d1", "d2", "d3", "d4", "d5")
    assert [lb.joints for lb in machine.limbs] == ["PRU", "PRU", "PRS"]
    assert machine.strokes.shape == (5, 2)


def test_to_dict_uses_file_names_and_metres(machine):
    d = machine.to_dict()
    assert d["limbs"][0]["link_length_m"] == pytest.approx(0.316)
    assert d["serial"]["base_height_m"] == pytest.approx(0.85)
    assert d["joint_limits"]["universal_deg"][1] == pytest.approx(52.0)
    assert d["tolerances"]["angle_deg"]["parallel"] == pytest.approx(0.05)


def _fails(raw, match, source="bad.toml"):
    with pytest.raises(MachineFileError, match=match) as exc:
        machine_from_dict(raw, source)
    msg = str(exc.value)
    assert msg.startswith(f"{source}: ") and "\n" not in msg
    return exc.value


def test_unknown_key(raw):
    raw["limbs"][1]["colour"] = "red"
    err = _fails(raw, r"limbs\[1\]\.colour: unknown key")
    assert err.field == "limbs[1].colour"


def test_unknown_top_level_table(raw):
    raw["extras"] = {}
    _fails(raw, r"extras: unknown key")


def test_wrong_type(raw):
    raw["limbs"][0]["link_length_m"] = "long"
    _fails(raw, r"limbs\[0\]\.link_length_m: must be a finite number in m, got 'long'")


def test_non_positive_length(raw):
    raw["limbs"][2]["link_length_m"] = -0.3
    _fails(raw, r"limbs\[2\]\.link_length_m: must be > 0 m, got -0\.3")


def test_inverted_range(raw):
    raw["serial"]["axes"][0]["stroke_m"] = [0.1, -0.1]
    _fails(raw, r"serial\.axes\[0\]\.stroke_m: inverted or empty range \[0\.1, -0\.1\] m")


def test_unknown_joint_letter(raw):
    raw["limbs"][0]["joints"] = "PRX"
    _fails(raw, r"limbs\[0\]\.joints: unknown joint letter 'X' in 'PRX' \(allowed letters: P, R, U, S\)")


def test_unsupported_joint_sequence(raw):
    raw["limbs"][0]["joints"] = "PUR"
    _fails(raw, r"joint sequence 'PUR' is not supported \(supported: PRU, PRS\)")


def test_bad_vector(raw):
    raw["limbs"][0]["slider_axis"] = [0, 0]
    _fails(raw, r"limbs\[0\]\.slider_axis: must be a list of 3 finite numbers")
    raw["limbs"][0]["slider_axis"] = [0, 0, 0]
    _fails(raw, r"must be a non-zero direction")


def test_geometry_checks(raw):
    r = copy.deepcopy(raw)
    r["limbs"][0]["revolute_axis"] = [0, 0, 1]
    _fails(r, r"revolute_axis: must be normal to slider_axis")
    r = copy.deepcopy(raw)
    r["serial"]["axes"][1]["direction"] = [0, 1, 0]
    _fails(r, r"serial\.axes: the two axis directions must be independent")


def test_error_lists(raw):
    r = copy.deepcopy(raw)
    r["limbs"][0]["errors"][1] = "x q"
    _fails(r, r"limbs\[0\]\.errors\[1\]: unknown component 'q'")
    r = copy.deepcopy(raw)
    r["limbs"][0]["errors"] = r["limbs"][0]["errors"][:3]
    _fails(r, r"limbs\[0\]\.errors: must list 5 frames")


def test_tolerance_errors(raw):
    r = copy.deepcopy(raw)
    r["tolerances"]["errors"] = {"dq_1_1": 1e-5}
    _fails(r, r"tolerances\.errors\.dq_1_1: not an error name")
    r = copy.deepcopy(raw)
    r["tolerances"]["angle_deg"] = -1
    _fails(r, r"tolerances\.angle_deg: must be >= 0 deg")


def test_joint_limit_range(raw):
    raw["joint_limits"]["spherical_deg"] = 200
    _fails(raw, r"joint_limits\.spherical_deg: must be in \[0, 180\] deg, got 200")


def test_missing_field(raw):
    del raw["limbs"][0]["stroke_m"]
    _fails(raw, r"limbs\[0\]\.stroke_m: missing")


def test_file_level_errors(tmp_path):
    with pytest.raises(MachineFileError, match=r"nope\.toml: no such file"):
        load_machine(tmp_path / "nope.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[machine\nname = 1")
    with pytest.raises(MachineFileError, match=r"broken\.toml: not valid TOML"):
        load_machine(bad)


def test_tolerance_overrides_in_si(raw):
    raw["tolerances"]["errors"] = {"dpsi_1_1": 0.02, "dx_1_1": 3e-5}
    m = machine_from_dict(raw)
    assert m.tolerances.overrides["dpsi_1_1"] == pytest.approx(math.radians(0.02))
    assert m.tolerances.overrides["dx_1_1"] == pytest.approx(3e-5)


def test_vectors_are_normalised(raw):
    raw["limbs"][0]["slider_axis"] = [0, 0, -2.0]
    m = machine_from_dict(raw)
    np.testing.assert_allclose(m.limbs[0].slider_axis, [0, 0, -1.0])


def test_joint_limits_must_be_positive(raw):
    raw["joint_limits"]["revolute_deg"] = 0
    _fails(raw, r"joint_limits\.revolute_deg: must be > 0 deg, got 0")


def test_collinear_platform_points(raw):
    raw["limbs"][2]["platform_point_m"] = [0.0, 0.0, 0.0]
    _fails(raw, r"limbs\[\*\]\.platform_point_m: the three points must not be collinear")


def test_tolerance_file_problems(tmp_path, machine):
    from hkmu.geometry.machine_file import load_tolerances
    from hkmu.model.errors import source_errors

    with pytest.raises(MachineFileError, match=r"cannot read"):
        load_tolerances(machine, tmp_path)  # a directory
    f = tmp_path / "t.csv"
    f.write_bytes(b"dx_1_1,\xff\xfe\n")
    with pytest.raises(MachineFileError, match=r"t\.csv: cannot read"):
        load_tolerances(machine, f)
    f.write_text("dx_9_9,1e-5\n")
    m = load_tolerances(machine, f)
    with pytest.raises(MachineFileError, match=r"t\.csv: tolerances\.errors\.dx_9_9: not an error of this machine"):
        source_errors(m)


def test_info_reports_chain_order_and_overrides_in_degrees(raw):
    raw["tolerances"]["errors"] = {"dpsi_1_1": 0.02}
    d = machine_from_dict(raw).to_dict()
    assert d["serial"]["chain_order"] == ["d5", "d4"]
    assert d["tolerances"]["errors"]["dpsi_1_1"] == pytest.approx(0.02)


def _variant(raw, edit, name="<variant>"):
    r = copy.deepcopy(raw)
    edit(r)
    return machine_from_dict(r, name)


def test_every_field_is_geometry_or_named_as_not(machine):
    """A field added to :class:`Machine` must be classified: part of the geometry key or not."""
    from dataclasses import fields

    from hkmu.geometry.machine import GEOMETRY_FIELDS, Machine

    not_geometry = {"name", "source", "notes", "tolerances", "raw", "study", "post"}
    assert set(GEOMETRY_FIELDS) | not_geometry == {f.name for f in fields(Machine)}
    assert len(set(GEOMETRY_FIELDS)) == len(GEOMETRY_FIELDS)


GEOMETRY_EDITS = {
    "link length": lambda r: r["limbs"][1].update(link_length_m=0.317),
    "stroke": lambda r: r["limbs"][2].update(stroke_m=[0.0, 0.48]),
    "base point": lambda r: r["limbs"][0].update(base_point_m=[0.0, 0.201, 0.0]),
    "error list": lambda r: r["limbs"][0].update(errors=["x y z", "x", "x", "x", "x"]),
    "joint limit": lambda r: r["joint_limits"].update(revolute_deg=31.0),
    "base height": lambda r: r["serial"].update(base_height_m=0.86),
    "serial axis": lambda r: r["serial"]["axes"][0].update(stroke_m=[-0.1, 0.11]),
    "tool offset": lambda r: r["platform"].update(tool_offset_m=0.01),
}


def test_geometry_key_ignores_names_and_tolerances_and_sees_every_geometry_change(raw):
    from hkmu.geometry.kinematics import _home_reference

    base = machine_from_dict(copy.deepcopy(raw), "a.toml")
    same = _variant(raw, lambda r: (r["machine"].update(name="other", notes="n"),
                                    r["tolerances"].update(zero_offset_m=1e-4)), "b.toml")
    assert same.geometry_key == base.geometry_key and same.tolerances.zero_offset != base.tolerances.zero_offset
    assert _home_reference(same) is _home_reference(base)  # one result for the two
    for what, edit in GEOMETRY_EDITS.items():
        other = _variant(raw, edit)
        assert other.geometry_key != base.geometry_key, what
    longer = _variant(raw, GEOMETRY_EDITS["link length"])
    ref = _home_reference(longer)
    assert ref is not _home_reference(base) and float(ref["z"]) != float(_home_reference(base)["z"])
    fresh = _home_reference.__wrapped__(longer)  # computed without the cache
    assert all(np.array_equal(ref[k], fresh[k], equal_nan=True) for k in fresh)


def test_the_geometry_cache_keeps_its_newest_entries_and_does_not_keep_failures():
    from hkmu.geometry.machine import cached_per_geometry

    calls = []

    class M:
        def __init__(self, key):
            self.geometry_key = key

    @cached_per_geometry(maxsize=2)
    def f(machine, scale=1):
        calls.append(machine.geometry_key)
        if machine.geometry_key == b"bad":
            raise ValueError("no")
        return machine.geometry_key * scale

    assert [f(M(b"a")), f(M(b"a")), f(M(b"a"), 2), f(M(b"b"))] == [b"a", b"a", b"aa", b"b"]
    assert calls == [b"a", b"a", b"b"]  # (a,) left when b came: the oldest of three
    f(M(b"a"), 2)  # a hit: (a, 2) is now newer than b
    f(M(b"c"))  # b leaves
    assert f(M(b"a"), 2) == b"aa" and len(calls) == 4
    f(M(b"b"))
    assert len(calls) == 5
    for _ in range(2):
        with pytest.raises(ValueError):
            f(M(b"bad"))
    assert calls.count(b"bad") == 2
