"""hkmu.post.apt: reading APT CLDATA cutter-location programs."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hkmu.core.exceptions import DataFileError
from hkmu.post.apt import ClProgram, Event, parse_cl, read_cl


def cl(*records: str, units: str | None = "UNITS/MM", **kw) -> ClProgram:
    """Parse a program of ``records`` (one per line), after a UNITS record unless ``units`` is None."""
    return parse_cl("\n".join(([units] if units else []) + list(records)), "t.apt", **kw)


def events(program: ClProgram, kind: str) -> list[Event]:
    return [e for e in program.events if e.kind == kind]


def refused(text: str, line: int | None, match: str = "", **kw) -> str:
    """The message of the DataFileError ``text`` raises; it names ``line`` (if given) and matches ``match``."""
    with pytest.raises(DataFileError) as info:
        parse_cl(text, "t.apt", **kw)
    message = str(info.value)
    assert "\n" not in message
    if line is not None:
        assert message.startswith(f"t.apt: line {line}: "), message
    assert match in message, message
    return message


# ---------------------------------------------------------------------------------------
# Points and moves
# ---------------------------------------------------------------------------------------


def test_goto_points_axes_and_lines():
    p = cl("GOTO/1,2,3", "GOTO/4,5,6,0,0.6,0.8", "GOTO/7,8,9", "goto / -1.5 , .5 , 1.2E-3 , +0 , -1 , 0")
    assert len(p) == 4 and p.source == "t.apt" and p.units == "mm"
    np.testing.assert_allclose(p.point, [[0.001, 0.002, 0.003], [0.004, 0.005, 0.006], [0.007, 0.008, 0.009],
                                         [-0.0015, 0.0005, 1.2e-6]], rtol=1e-15, atol=0)
    np.testing.assert_allclose(p.axis, [[0, 0, 1], [0, 0.6, 0.8], [0, 0.6, 0.8], [0, -1, 0]], rtol=0, atol=1e-16)
    np.testing.assert_array_equal(p.line, [2, 3, 4, 5])
    assert not p.rapid.any() and not p.arc.any()
    assert np.isnan(p.feed).all()  # no FEDRAT yet
    assert not p.point.flags.writeable


def test_a_near_unit_axis_is_normalised():
    p = cl("GOTO/0,0,0,0,0,1.0005")
    np.testing.assert_array_equal(p.axis, [[0, 0, 1]])
    p = cl("GOTO/0,0,0,0.6,0,0.8001")
    assert np.linalg.norm(p.axis[0]) == pytest.approx(1.0, abs=1e-15)


def test_from_is_a_rapid_start_point_and_godlta_moves_relative():
    p = cl("FROM/0,0,100,0,0,1", "FEDRAT/500", "GOTO/10,0,100", "GODLTA/0,0,-5", "GODLTA/-20", "GODLTA/1,2,3")
    np.testing.assert_allclose(p.point * 1000, [[0, 0, 100], [10, 0, 100], [10, 0, 95], [10, 0, 75], [11, 2, 78]])
    np.testing.assert_array_equal(p.rapid, [True, False, False, False, False])
    assert np.isnan(p.feed[0]) and (p.feed[1:] == 0.5).all()


def test_rapid_applies_to_the_next_point_only():
    p = cl("FEDRAT/1000", "GOTO/0,0,0", "RAPID", "GOTO/1,0,0", "GOTO/2,0,0", "RAPID/ON", "PPRINT between",
           "GOTO/3,0,0", "GOTO/4,0,0", "rapid", "GOTO/5,0,0")
    np.testing.assert_array_equal(p.rapid, [False, True, False, True, False, True])
    np.testing.assert_array_equal(np.isnan(p.feed), p.rapid)
    assert (p.feed[~p.rapid] == 1.0).all()


def test_origin_is_added_after_the_units():
    p = cl("GOTO/10,20,30", "CIRCLE/0,20,30,0,0,1,10", "GOTO/0,30,30", origin=(1.0, -2.0, 0.5))
    np.testing.assert_allclose(p.point[0], [1.01, -1.98, 0.53], rtol=0, atol=1e-15)
    np.testing.assert_allclose(p.point[-1], [1.0, -1.97, 0.53], rtol=0, atol=1e-15)
    centre = np.array([1.0, -1.98, 0.53])
    np.testing.assert_allclose(np.linalg.norm(p.point - centre, axis=1), 0.01, rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Units and feeds
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("word", ["INCHES", "inch", "Inch"])
def test_inches_convert_points_feeds_and_cutters(word):
    p = cl("FEDRAT/10,IPM", "GOTO/1,2,-0.5", "FEDRAT/20", "GOTO/1,1,1", "CUTTER/0.5,0.125", units=f"UNITS/{word}")
    assert p.units == "inch"
    np.testing.assert_array_equal(p.point[0], [0.0254, 0.0508, -0.0127])
    np.testing.assert_allclose(p.feed, [0.254, 0.508], rtol=1e-15)
    assert events(p, "cutter")[0].values == (0.0127, 0.003175)


@pytest.mark.parametrize("record, m_per_min", [
    ("FEDRAT/250", 0.25), ("FEDRAT/250,MMPM", 0.25), ("FEDRAT/ MMPM , 250", 0.25), ("FEDRAT/10,IPM", 0.254),
    ("FEDRAT/IPM,10", 0.254), ("fedrat/2.5E2,mmpm", 0.25), ("FEDRAT/+.5", 0.0005),
])
def test_feed_forms(record, m_per_min):
    assert cl(record, "GOTO/0,0,0").feed[0] == pytest.approx(m_per_min, rel=1e-15)


def test_the_units_argument_applies_only_without_a_units_record():
    p = parse_cl("GOTO/1,0,0\nFEDRAT/10\nGOTO/2,0,0", "t.apt", units="inch")
    assert p.units == "inch" and p.point[0, 0] == 0.0254 and p.feed[1] == pytest.approx(0.254)
    assert p.notes == ()
    p = parse_cl("GOTO/1,0,0\nUNITS/MM", "t.apt", units="mm")  # the record may come after the points
    assert p.units == "mm" and p.point[0, 0] == 0.001 and p.notes == ()
    p = parse_cl("UNITS/MM\nGOTO/1,0,0", "t.apt", units="inch")
    assert p.units == "mm" and p.point[0, 0] == 0.001
    assert p.notes == ("UNITS/MM at line 1 is used, not --units inch",)


def test_no_units_is_refused_naming_the_option():
    message = refused("GOTO/1,2,3\nFINI", None)
    assert message == "t.apt: UNITS: the program has no UNITS record; say the units with --units mm|inch"


# ---------------------------------------------------------------------------------------
# Other records: events, notes, carried text
# ---------------------------------------------------------------------------------------


def test_spindle_forms():
    p = cl("SPINDL/1200,CLW", "SPINDL/RPM,800,CCLW", "SPINDL/OFF", "SPINDL/ON", "spindl / 3000",
           "SPINDL/1500,CCLW,RANGE,2", "GOTO/0,0,0")
    assert [e.values for e in events(p, "spindle")] == [(1200.0, "CLW"), (800.0, "CCLW"), (None, "OFF"),
                                                      (None, "ON"), (3000.0, "CLW"), (1500.0, "CCLW")]
    assert [e.line for e in events(p, "spindle")] == [2, 3, 4, 5, 6, 7]
    assert events(p, "spindle")[1].text == "SPINDL/RPM,800,CCLW"


@pytest.mark.parametrize("word", ["ON", "OFF", "FLOOD", "MIST", "THRU", "AIR"])
def test_coolant_words(word):
    p = cl(f"COOLNT/{word.lower()}", "GOTO/0,0,0")
    assert [(e.kind, e.values, e.index) for e in p.events] == [("coolant", (word,), 0)]


def test_tools_cutters_and_tool_data():
    p = cl("LOADTL/5", "LOADTL/7,LENGTH,100", "LOAD/TOOL,12", "CUTTER/10,2", "CUTTER/10,1,2,3,4,5,6",
           "TLDATA/MILL,10,2,50,0", "GOTO/0,0,0")
    assert [e.values for e in events(p, "tool")] == [(5,), (7,), (12,)]
    assert events(p, "cutter")[0].values == (0.01, 0.002)
    np.testing.assert_allclose(events(p, "cutter")[1].values, (0.01, 0.001, 0.002, 0.003, 4, 5, 0.006))
    assert events(p, "tldata")[0].values == (10.0, 2.0, 50.0, 0.0)
    assert events(p, "tldata")[0].text == "TLDATA/MILL,10,2,50,0"


def test_multax_tool_path_paint_end_of_path_and_stops():
    p = cl("MULTAX", "MULTAX/ON", "MULTAX/off", "TOOL PATH/Roughing.1,TOOL,T1", "TOOL_PATH/FINISH",
           "PAINT/COLOR,3", "GOTO/0,0,0", "STOP", "OPSTOP", "END-OF-PATH")
    assert [e.values for e in events(p, "multax")] == [("ON",), ("ON",), ("OFF",)]
    assert [e.values for e in events(p, "tool_path")] == [("Roughing.1", "TOOL", "T1"), ("FINISH",)]
    assert events(p, "tool_path")[0].text == "TOOL PATH/Roughing.1,TOOL,T1"
    assert events(p, "paint")[0].values == ("COLOR", 3.0)
    assert [(e.values, e.index) for e in events(p, "stop")] == [(("STOP",), 1), (("OPSTOP",), 1)]
    assert [(e.values, e.index, e.line) for e in events(p, "end_of_path")] == [((), 1, 11)]


def test_partno_msys_and_the_order_of_events():
    p = cl("PARTNO BRACKET 42-A", "MSYS/0,0,0,1,0,0,0,1,0", "LOADTL/1", "GOTO/0,0,0", "COOLNT/ON", "GOTO/1,0,0",
           "SPINDL/OFF")
    assert p.partno == "BRACKET 42-A"
    assert p.notes == ("MSYS/0,0,0,1,0,0,0,1,0 at line 3 is reported, not applied (the points are used as written)",)
    assert [(e.kind, e.index) for e in p.events] == [("tool", 0), ("coolant", 1), ("spindle", 2)]
    assert cl("PARTNO/P1", "GOTO/0,0,0").partno == "P1"
    assert cl("GOTO/0,0,0").partno is None


def test_unknown_records_are_carried_and_listed_once():
    p = cl("PPRINT first", "PPRINT/second, with commas", "INSERT G54", "GOTO/0,0,0", "FOO/1,2", "GOHOME",
           "TRACUT/NOMORE", "TRACUT/1,0,0,0,0,1,0,0,0,0,1,0")
    assert p.unknown == ("FOO", "GOHOME", "INSERT", "PPRINT", "TRACUT")
    assert p.carried == ((2, "PPRINT first"), (3, "PPRINT/second, with commas"), (4, "INSERT G54"), (6, "FOO/1,2"),
                         (7, "GOHOME"), (8, "TRACUT/NOMORE"), (9, "TRACUT/1,0,0,0,0,1,0,0,0,0,1,0"))
    assert [n.split(" at line ")[1][:2] for n in p.notes] == ["7 ", "9 "]  # TRACUT/NOMORE ends a TRACUT
    assert cl("PPRINT a", "GOTO/0,0,0", "PPRINT b").unknown == ("PPRINT",)


def test_listing_text_is_skipped_and_sequence_numbers_are_tolerated():
    text = ("==== CATIA V5 APT listing ====\n\n   \nCreated by CAM operator\n10 UNITS/MM\n20 GOTO/1,2,3\n"
            "12.5 GOTO/4,5,6\n1.0, 2.0, 3.0\n30 $$ a numbered comment\n-----\nEnd of listing\nFINI\n"
            "after the end\n\nGOTO/9,9,9\n")
    p = parse_cl(text, "t.apt")
    assert len(p) == 1 and p.point[0, 2] == 0.003
    assert p.skipped == (1, 4, 7, 8, 10, 11, 13, 15)
    assert [(e.kind, e.values, e.line) for e in p.events] == [("comment", ("a numbered comment",), 9)]


def test_end_ends_the_program():
    p = cl("GOTO/0,0,0", "END", "GOTO/1,1,1")
    assert len(p) == 1 and p.skipped == (4,)


# ---------------------------------------------------------------------------------------
# Comments and continuation lines
# ---------------------------------------------------------------------------------------


def test_whole_line_and_trailing_comments():
    p = cl("$$ OPERATION: ROUGHING", "GOTO/1,2,3 $$ approach", "$$", "GOTO/4,5,6$$tight", "SPINDL/OFF $$ stop it")
    assert [(e.kind, e.index, e.line, e.text, e.values) for e in p.events] == [
        ("comment", 0, 2, "$$ OPERATION: ROUGHING", ("OPERATION: ROUGHING",)),
        ("comment", 0, 3, "$$ approach", ("approach",)),
        ("comment", 1, 4, "$$", ("",)),
        ("comment", 1, 5, "$$tight", ("tight",)),
        ("comment", 2, 6, "$$ stop it", ("stop it",)),
        ("spindle", 2, 6, "SPINDL/OFF", (None, "OFF"))]
    np.testing.assert_array_equal(p.point[1], [0.004, 0.005, 0.006])


def test_continued_records_join_and_keep_their_first_line():
    p = cl("GOTO/1,2,$", "  3", "GOTO/4, $", "5, $ $$ a comment inside", "6,0,0,1", "GOTO/7,8,9.$", "5",
           "PPRINT A LONG $", "TEXT")
    np.testing.assert_array_equal(p.point, [[0.001, 0.002, 0.003], [0.004, 0.005, 0.006], [0.007, 0.008, 0.0095]])
    np.testing.assert_array_equal(p.line, [2, 4, 7])
    assert p.carried == ((9, "PPRINT A LONG TEXT"),)
    assert [(e.line, e.values, e.index) for e in p.events] == [(5, ("a comment inside",), 1)]


def test_a_continued_goto_is_still_checked_on_its_first_line():
    refused("UNITS/MM\nGOTO/1,$\n2,$\n3,4", 2, "GOTO needs 3 or 6 numbers, got 4")
    refused("UNITS/MM\nGOTO/1,2,$\n", 2, "continued ($) past the end of the file")


# ---------------------------------------------------------------------------------------
# Arcs
# ---------------------------------------------------------------------------------------


def _angles(points, centre):
    d = points - centre
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def _sagitta(points, centre):
    """The largest distance between the chords and a circle about ``centre`` through the points."""
    r = np.linalg.norm(points - centre, axis=1)
    mid = 0.5 * (points[1:] + points[:-1])
    return np.max(0.5 * (r[1:] + r[:-1]) - np.linalg.norm(mid - centre, axis=1))


def test_a_quarter_arc_counter_clockwise_about_z():
    tol = 2e-6
    p = cl("FEDRAT/800", "GOTO/20,0,-5", "CIRCLE/0,0,-5,0,0,1,20,0.01,0.5,10", "GOTO/0,20,-5", "GOTO/0,30,-5",
           chord_tol_m=tol)
    c, r = np.array([0, 0, -0.005]), 0.02
    pts = p.point[:-1]
    np.testing.assert_allclose(np.linalg.norm(pts - c, axis=1), r, rtol=1e-12)
    ang = _angles(pts, c)
    assert ang[0] == 0 and (np.diff(ang) > 0).all() and ang[-1] == pytest.approx(math.pi / 2, abs=1e-12)
    np.testing.assert_allclose(np.diff(ang), np.diff(ang)[0], rtol=1e-9)  # equal steps
    assert _sagitta(pts, c) <= tol
    k = len(pts) - 1
    assert r * (1 - math.cos(math.pi / 2 / (k - 1) / 2)) > tol  # one point fewer would not do
    np.testing.assert_array_equal(pts[-1], [0.0, 0.02, -0.005])  # exactly the GOTO's point
    np.testing.assert_array_equal(p.arc, [False] + [True] * k + [False])
    np.testing.assert_array_equal(p.line, [3] + [5] * k + [6])
    assert (p.feed == 0.8).all() and not p.rapid.any()
    np.testing.assert_array_equal(p.axis, np.tile([0, 0, 1.0], (len(p), 1)))


def test_a_negative_axis_goes_the_long_way_round():
    p = cl("GOTO/20,0,0", "CIRCLE/0,0,0,0,0,-1,20", "GOTO/0,20,0")
    ang = _angles(p.point, np.zeros(3))
    assert (np.diff(ang) < 0).all()  # clockwise seen from +z
    assert ang[-1] == pytest.approx(-1.5 * math.pi, abs=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p.point, axis=1), 0.02, rtol=1e-12)


def test_a_full_circle_and_the_events_after_it():
    p = cl("GOTO/5,0,0", "FEDRAT/100", "CIRCLE/0,0,0,0,0,1,5", "COOLNT/ON", "GOTO/5,0,0", "SPINDL/OFF", "GOTO/6,0,0",
           chord_tol_m=1e-6)
    ang = _angles(p.point[:-1], np.zeros(3))
    assert (np.diff(ang) > 0).all() and ang[-1] == pytest.approx(2 * math.pi, abs=1e-12)
    assert _sagitta(p.point[:-1], np.zeros(3)) <= 1e-6
    k = int(p.arc.sum())
    assert len(p) == k + 2
    assert [(e.kind, e.index) for e in p.events] == [("coolant", 1), ("spindle", k + 1)]


def test_an_arc_in_a_tilted_plane():
    n = np.array([1.0, -2.0, 2.0]) / 3.0
    e0 = np.array([2.0, 2.0, 1.0]) / 3.0
    w = np.cross(n, e0)
    c, r = np.array([10.0, 20.0, 30.0]), 7.0
    start, end = c + r * e0, c + r * (math.cos(2.0) * e0 + math.sin(2.0) * w)
    def fmt(v):
        return ",".join(repr(float(x)) for x in v)

    p = cl(f"GOTO/{fmt(start)}", f"CIRCLE/{fmt(c)},1,-2,2,{r!r}", f"GOTO/{fmt(end)}", chord_tol_m=1e-7)
    pts, cm = p.point / 0.001, c
    np.testing.assert_allclose(np.linalg.norm(pts - cm, axis=1), r, rtol=1e-12)
    np.testing.assert_allclose((pts - cm) @ n, 0, atol=1e-12)
    d = pts - cm
    ang = np.unwrap(np.arctan2(d @ w, d @ e0))
    assert (np.diff(ang) > 0).all() and ang[-1] == pytest.approx(2.0, abs=1e-12)
    assert _sagitta(p.point, c * 0.001) <= 1e-7


def test_a_helical_arc_interpolates_the_height():
    p = cl("GOTO/10,0,0", "CIRCLE/0,0,0,0,0,1,10", "GOTO/-10,0,-4")
    ang = _angles(p.point, np.zeros(3))
    np.testing.assert_allclose(p.point[:, 2], -0.004 * ang / math.pi, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(p.point[:, :2], axis=1), 0.01, rtol=1e-12)


def test_the_tool_axis_is_slerped_along_the_arc():
    a1 = np.array([math.sin(0.6), 0.0, math.cos(0.6)])
    p = cl("GOTO/10,0,0,0,0,1", "CIRCLE/0,0,0,0,0,1,10", f"GOTO/0,10,0,{float(a1[0])!r},0,{float(a1[2])!r}")
    np.testing.assert_allclose(np.linalg.norm(p.axis, axis=1), 1.0, atol=1e-15)
    tilt = np.arctan2(p.axis[:, 0], p.axis[:, 2])
    assert (np.diff(tilt) > 0).all()
    np.testing.assert_allclose(p.axis[:, 1], 0.0, atol=1e-15)
    ang = _angles(p.point, np.zeros(3))
    np.testing.assert_allclose(tilt, 0.6 * ang / (math.pi / 2), atol=1e-12)  # angle fraction
    np.testing.assert_allclose(p.axis[-1], a1, rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------
# Malformed records
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("record, match", [
    ("GOTO/1,2,3,4", "GOTO needs 3 or 6 numbers, got 4"),
    ("GOTO/1,2", "GOTO needs 3 or 6 numbers, got 2"),
    ("GOTO/1,2,3,", "GOTO field 4 must be a number, got ''"),
    ("GOTO/1,2,x", "GOTO field 3 must be a number, got 'x'"),
    ("GOTO/1,,3", "GOTO field 2 must be a number, got ''"),
    ("GOTO/1_0,2,3", "GOTO field 1 must be a number, got '1_0'"),
    ("GOTO", "GOTO needs x,y,z[,i,j,k] after /"),
    ("GOTO 1,2,3", "GOTO needs a / before its arguments"),
    ("GOTO/nan,0,0", "the point (nan, 0, 0) must be finite"),
    ("GOTO/1e300,0,0", "within 1000 m"),
    ("GOTO/0,0,0,0,0,2", "the tool axis must be a unit vector, its length is 2"),
    ("GOTO/0,0,0,0,0,0", "the tool axis must be a unit vector, its length is 0"),
    ("GOTO/0,0,0,0,0,inf", "the tool axis must be finite"),
    ("FEDRAT/-1", "FEDRAT: the feed must be a finite number > 0, got -1"),
    ("FEDRAT/0,MMPM", "the feed must be a finite number > 0, got 0"),
    ("FEDRAT/fast", "FEDRAT field 1 must be a number or MMPM or IPM, got 'fast'"),
    ("FEDRAT/0.1,IPR", "a feed per revolution is not supported"),
    ("FEDRAT/MMPR,0.1", "a feed per revolution is not supported"),
    ("FEDRAT/10,20", "FEDRAT needs one number"),
    ("FEDRAT/MMPM", "FEDRAT needs a feed"),
    ("CIRCLE/0,0,0,0,0,1", "CIRCLE needs at least 7 numbers"),
    ("CIRCLE/0,0,0,0,0,0,5", "the axis (i, j, k) must not be zero"),
    ("CIRCLE/0,0,0,0,0,1,-5", "the radius must be > 0"),
    ("CIRCLE/0,0,a,0,0,1,5", "CIRCLE field 3 must be a number, got 'a'"),
    ("SPINDL/SFM,200", "constant surface speed is not supported"),
    ("LOADTL/2.5", "the tool number must be a whole number"),
    ("UNITS/CM", "UNITS must be MM, INCHES or INCH"),
    ("UNITS/INCHES", "UNITS/INCHES disagrees with UNITS/MM at line 1"),
    ("CUTTER/ten", "CUTTER field 1 must be a number"),
])
def test_malformed_records_name_their_line(record, match):
    refused(f"UNITS/MM\nGOTO/10,0,0\n$$ comment\n\n{record}\nGOTO/0,10,0\n", 5, match)


def test_a_bad_axis_is_reported_at_the_record_that_gave_it():
    refused("UNITS/MM\nGOTO/0,0,0\nGOTO/1,0,0,0,0,0.9\nGOTO/2,0,0\n", 3, "its length is 0.9")


def test_circles_without_their_goto_or_off_the_circle_are_refused():
    refused("UNITS/MM\nGOTO/10,0,0\nCIRCLE/0,0,0,0,0,1,10\nFINI", 3, "not followed by a GOTO of its end point")
    refused("UNITS/MM\nGOTO/10,0,0\nCIRCLE/0,0,0,0,0,1,10\nFROM/0,10,0", 3, "(FROM at line 4)")
    refused("UNITS/MM\nGOTO/10,0,0\nCIRCLE/0,0,0,0,0,1,10\nCIRCLE/0,0,0,0,0,1,10\nGOTO/0,10,0", 3, "GOTO")
    refused("UNITS/MM\nGOTO/10,0,0\nCIRCLE/0,0,0,0,0,1,10\nRAPID\nGOTO/0,10,0", 3, "a RAPID move cannot be")
    refused("UNITS/MM\nCIRCLE/0,0,0,0,0,1,10\nGOTO/0,10,0", 2, "needs a current point")
    refused("UNITS/MM\nGOTO/10,0,0\nCIRCLE/0,0,0,0,0,1,10\nGOTO/0,10.02,0", 3, "the arc's end point is 0.01002 m")
    refused("UNITS/MM\nGOTO/9.9,0,0\nCIRCLE/0,0,0,0,0,1,10\nGOTO/0,10,0", 3, "the arc's start point is 0.0099 m")
    refused("UNITS/MM\nGOTO/10,0,0,0,0,1\nCIRCLE/0,0,0,0,0,1,10\nGOTO/0,10,0,0,0,-1", 3, "turns by 180 deg")
    refused("UNITS/MM\nGOTO/1000,0,0\nCIRCLE/0,0,0,0,0,1,1000\nGOTO/0,1000,0", 3, "needs", chord_tol_m=1e-15)


def test_an_arc_within_the_tolerance_of_its_radius_is_accepted():
    p = cl("GOTO/10.005,0,0", "CIRCLE/0,0,0,0,0,1,10", "GOTO/0,9.996,0")  # 1e-3 r = 10 um
    np.testing.assert_array_equal(p.point[-1], [0, 9.996 * 0.001, 0])  # exactly the GOTO
    ang = _angles(p.point, np.zeros(3))
    np.testing.assert_allclose(np.linalg.norm(p.point, axis=1), 0.010005 - 0.000009 * ang / (math.pi / 2),
                               rtol=1e-12)  # no step at the ends: the distance goes with the angle
    p = cl("GOTO/0.0005,0,0", "CIRCLE/0,0,0,0,0,1,0.0001", "GOTO/0,0.0001,0")  # 1 um absolute
    assert p.arc.sum() >= 1


def test_no_points_is_refused():
    assert refused("UNITS/MM\nFEDRAT/100\nFINI", None) == "t.apt: no GOTO record (the program has no tool points)"


def test_bad_arguments_are_value_errors():
    for kw in ({"units": "cm"}, {"origin": (0, 0)}, {"origin": (0, 0, math.nan)}, {"chord_tol_m": 0.0}):
        with pytest.raises(ValueError):
            parse_cl("UNITS/MM\nGOTO/0,0,0", **kw)


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------


def test_read_cl_reads_files_and_refuses_what_is_not_text(tmp_path):
    f = tmp_path / "part.aptsource"
    f.write_bytes(b"\xef\xbb\xbfUNITS/MM\r\nGOTO/1,2,3\r\n$$ caf\xc3\xa9\r\nFINI\r\n")
    p = read_cl(f, origin=(0, 0, 1))
    assert p.source == str(f) and p.point[0, 2] == pytest.approx(1.003, abs=1e-15) and p.events[0].values == ("café",)
    f.write_bytes(b"UNITS/MM\nPPRINT Op\xe9ration\nGOTO/1,2,3\n")
    p = read_cl(f)
    assert p.carried == ((2, "PPRINT Opération"),) and "read as Latin-1" in p.notes[0]
    f.write_bytes(b"UNITS/MM\n\x00\x01")
    with pytest.raises(DataFileError, match="cannot read \\(not text"):
        read_cl(f)
    with pytest.raises(DataFileError, match="cannot read \\("):
        read_cl(tmp_path / "missing.apt")
    with pytest.raises(DataFileError, match="cannot read \\(a folder"):
        read_cl(tmp_path)


# ---------------------------------------------------------------------------------------
# Round trip
# ---------------------------------------------------------------------------------------

coordinate = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False, allow_infinity=False)
direction = st.lists(st.floats(min_value=-1.0, max_value=1.0, allow_nan=False), min_size=3, max_size=3).filter(
    lambda v: math.fsum(x * x for x in v) > 0.01)
blank = st.sampled_from(["", " ", "  ", "\t"])


@st.composite
def programs(draw):
    """APT text of random GOTOs (axis or not), random blanks and continuation splits; and the expected values."""
    n = draw(st.integers(1, 12))
    lines, points, axes, axis = ["UNITS/MM"], [], [], np.array([0.0, 0.0, 1.0])
    for _ in range(n):
        p = draw(st.lists(coordinate, min_size=3, max_size=3))
        a = draw(st.one_of(st.none(), direction))
        nums = p if a is None else p + [float(x) for x in np.array(a) / np.linalg.norm(a)]
        sep = [draw(blank) + "," + draw(blank) for _ in nums[1:]]
        body = draw(st.sampled_from(["GOTO", "goto", "Goto"])) + draw(blank) + "/" + draw(blank) + repr(nums[0])
        body += "".join(s + repr(v) for s, v in zip(sep, nums[1:], strict=True))
        cuts = sorted(draw(st.sets(st.integers(5, max(5, len(body) - 1)), max_size=2)))
        pieces = [body[i:j] for i, j in zip([0, *cuts], [*cuts, len(body)], strict=True)]
        lines += [piece + "$" for piece in pieces[:-1]] + [draw(blank) + pieces[-1] + draw(blank)]
        if a is not None:
            axis = np.array(nums[3:])
        points.append(p)
        axes.append(axis)
    return "\n".join(lines), np.array(points), np.array(axes)


@settings(max_examples=150, deadline=None)
@given(programs())
def test_written_programs_read_back(case):
    text, points, axes = case
    p = parse_cl(text, "t.apt")
    np.testing.assert_array_equal(p.point, points * 0.001)
    np.testing.assert_allclose(p.axis, axes / np.linalg.norm(axes, axis=1)[:, None], rtol=0, atol=1e-15)
    assert p.skipped == () and p.carried == () and p.events == ()
