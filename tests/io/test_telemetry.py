import logging
import math
import os
from datetime import datetime
from pathlib import Path

import pytest

from sitelens.errors import FormatError
from sitelens.io.telemetry import CSV_COLUMNS, Telemetry, TelemetryRecord, read_telemetry, write_csv

SRT = Path(__file__).resolve().parents[1] / "fixtures" / "srt"
DATA = Path(os.environ.get("SITELENS_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")) / "dji_srt_telemetry"

# first record of every firmware layout, values read off the files by eye
FIRST = {
    "MAVIC3.srt": dict(t_s=0.0, frame=1, lat=3.41531, lon=-3.37440, rel_alt_m=-2.4, abs_alt_m=0.401,
                       focal_len_mm=24.0, timestamp=datetime(2021, 12, 25, 12, 27, 52, 373000)),
    "m2zoom.SRT": dict(t_s=0.0, frame=1, lat=31.452012, lon=74.398751, abs_alt_m=213.983002, focal_len_mm=24.0,
                       timestamp=datetime(2020, 4, 2, 15, 19, 58, 720764)),
    "air2s.srt": dict(frame=1, lat=41.424724, lon=2.234156, abs_alt_m=117.0),
    "mavic_air2.srt": dict(frame=1, lat=41.420684, lon=2.162162, abs_alt_m=27.3),
    "mavic_air.SRT": dict(frame=1, lat=None, lon=None, abs_alt_m=None, timestamp=datetime(2018, 2, 19, 8, 4, 51, 265847)),
    "matrice_300.srt": dict(t_s=0.0, lat=36.6146, lon=-6.1120, rel_alt_m=0.3, abs_alt_m=None,  # GPS(lat,lon,0.0M): lat first
                            timestamp=datetime(2022, 6, 21, 16, 6, 17)),
    "mavic_pro.SRT": dict(t_s=1.0, frame=None, lat=-20.2533, lon=149.0251, rel_alt_m=1.9, home_lat=-20.2532,
                          home_lon=149.0251, timestamp=datetime(2017, 8, 5, 14, 11, 51)),
    "old_format.SRT": dict(t_s=1.0, lat=-20.2533, lon=149.0251, rel_alt_m=1.9, timestamp=datetime(2017, 8, 5, 14, 11, 51)),
    "mavic_pro_buggy.SRT": dict(lat=42.4668, lon=-1.2218, rel_alt_m=0.0, home_lat=42.4668, home_lon=-1.2218),
    "mavic_mini.SRT": dict(t_s=0.0, lat=48.0771, lon=-121.7458, rel_alt_m=200.70, abs_alt_m=None, timestamp=None),
    "p4_rtk.SRT": dict(lat=-34.237922, lon=-58.851745, rel_alt_m=85.80, home_lat=-34.232707, home_lon=-58.847509,
                       gimbal_pitch_deg=-24.4, gimbal_roll_deg=0.0, gimbal_yaw_deg=110.4,
                       drone_pitch_deg=2.7, drone_roll_deg=-7.0, drone_yaw_deg=110.1),
    "p4p_sample.SRT": dict(lat=47.4692, lon=8.2090, rel_alt_m=45.60),
    "mix_p4rtk_mavic2pro.srt": dict(t_s=904.904, lat=-34.650200, lon=-59.409424, rel_alt_m=17.39,
                                    gimbal_pitch_deg=-27.3, gimbal_yaw_deg=-76.0, drone_yaw_deg=-75.0),
    "broken_incomplete.SRT": dict(t_s=1.0, lat=-34.7383, lon=-58.4563, rel_alt_m=20.1),
}
COUNTS = {"MAVIC3.srt": 5, "m2zoom.SRT": 5, "mavic_air.SRT": 2, "matrice_300.srt": 5, "mavic_pro_buggy.SRT": 35,
          "p4p_sample.SRT": 5, "mix_p4rtk_mavic2pro.srt": 12, "broken_incomplete.SRT": 19}


@pytest.mark.parametrize("name", sorted(FIRST))
def test_first_record_of_every_layout(name):
    tel = read_telemetry(SRT / name)
    r = tel[0]
    for field, want in FIRST[name].items():
        got = getattr(r, field)
        if isinstance(want, float):
            assert got == pytest.approx(want, abs=1e-9), field
        else:
            assert got == want, field
    if name in COUNTS:
        assert len(tel) == COUNTS[name]
    times = [x.t_s for x in tel]
    assert times == sorted(times)


def test_mavic3_per_frame_timing_and_m2_focal_units():
    tel = read_telemetry(SRT / "MAVIC3.srt")
    assert [r.t_s for r in tel] == pytest.approx([0.0, 0.02, 0.04, 0.06, 0.08])
    assert [r.frame for r in tel] == [1, 2, 3, 4, 5]
    assert read_telemetry(SRT / "m2zoom.SRT")[3].abs_alt_m == pytest.approx(213.977005)


def test_gimbal_block_of_newer_bracket_firmware(tmp_path):
    # newer Mavic 3 / Mini 3 firmware append the gimbal attitude in one bracket
    p = tmp_path / "gb.srt"
    p.write_text((SRT / "MAVIC3.srt").read_text().replace(
        "abs_alt: 0.401] </font>", "abs_alt: 0.401] [gb_yaw: -147.3 gb_pitch: -89.9 gb_roll: 0.0] </font>"))
    r = read_telemetry(p)[2]
    assert (r.gimbal_yaw_deg, r.gimbal_pitch_deg, r.gimbal_roll_deg) == (-147.3, -89.9, 0.0)
    assert r.abs_alt_m == 0.401 and r.rel_alt_m == -2.4


def test_mixed_layouts_in_one_file():
    tel = read_telemetry(SRT / "mix_p4rtk_mavic2pro.srt")
    r = tel[6]  # first Mavic 2 Pro block: bracketed fields, FrameCnt restarts
    assert r.frame == 2 and r.lat == pytest.approx(-34.651180) and r.lon == pytest.approx(-59.409483)
    assert r.abs_alt_m == pytest.approx(120.060997) and r.focal_len_mm == pytest.approx(28.0)
    assert r.gimbal_yaw_deg is None


def test_no_fix_blocks_are_none_not_errors():
    tel = read_telemetry(SRT / "mavic_pro_buggy.SRT")
    no_fix = [i + 1 for i, r in enumerate(tel) if not r.has_position]
    assert no_fix == list(range(15, 31))  # blocks 15-30 read GPS(N/A,N/A,n)
    assert tel[14].rel_alt_m == 0.0
    # interpolation never invents a position next to a no-fix record
    assert tel.at(14.5) is not None and tel.at(14.5).lat is None
    assert tel.at(13.5).lat == pytest.approx(42.4668)


def test_time_matching_1hz_legacy_against_30fps_video():
    tel = read_telemetry(SRT / "p4_rtk.SRT")  # records at 0, 1, 2, 3, 4 s
    r0, r1 = tel[0], tel[1]
    mid = tel.for_frame(15, 30.0)  # t = 0.5 s, between the first two records
    assert mid.t_s == 0.5
    assert mid.lat == pytest.approx((r0.lat + r1.lat) / 2)
    assert mid.lon == pytest.approx((r0.lon + r1.lon) / 2)
    assert mid.gimbal_yaw_deg == pytest.approx((110.4 + 110.5) / 2)
    assert tel.for_frame(30, 30.0) == r1  # exactly on a record
    assert tel.for_frame(4 * 30 + 15, 30.0).lat == tel[4].lat  # held for 0.5 s after the end
    assert tel.for_frame(6 * 30, 30.0) is None  # 2 s past the end: beyond the gap
    assert tel.at(0.5, max_gap_s=0.4) is None
    legacy = read_telemetry(SRT / "mavic_pro.SRT")  # first cue starts at 1 s
    assert legacy.for_frame(0, 30.0).lat == pytest.approx(-20.2533)
    assert legacy.for_frame(0, 30.0, max_gap_s=0.5) is None


def test_yaw_interpolates_on_the_short_arc():
    tel = Telemetry([TelemetryRecord(t_s=0.0, lat=1.0, lon=179.9, gimbal_yaw_deg=179.0),
                     TelemetryRecord(t_s=1.0, lat=1.0, lon=-179.9, gimbal_yaw_deg=-179.0)])
    r = tel.at(0.25)
    assert r.gimbal_yaw_deg == pytest.approx(179.5)
    assert abs(r.lon) == pytest.approx(179.95)
    assert tel.at(0.5).gimbal_yaw_deg == pytest.approx(180.0)


def test_truncated_file_keeps_complete_blocks_and_warns(caplog, tmp_path):
    with caplog.at_level(logging.WARNING, logger="sitelens.io.telemetry"):
        tel = read_telemetry(SRT / "broken_incomplete.SRT")
    assert len(tel) == 19 and tel[-1].t_s == 19.0 and tel[-1].rel_alt_m == pytest.approx(7.7)
    assert any("block 20" in m for m in caplog.messages)
    # cut inside a bracket
    text = (SRT / "MAVIC3.srt").read_text()
    p = tmp_path / "cut.srt"
    p.write_text(text[: text.rindex("[longitude")] + "[longitude: -3.37")
    assert len(read_telemetry(p)) == 4
    # nothing complete at all
    p.write_text(text[: text.index("[latitude")])
    p.write_text("1\n00:00:00,000 --> 00:00:00,020\n[latitude: 3.41")
    with pytest.raises(FormatError, match="cut.srt"):
        read_telemetry(p)


def _edit(tmp_path, name, old, new, count=1, block=2):
    blocks = (SRT / name).read_text().split("\n\n")
    blocks[block - 1] = blocks[block - 1].replace(old, new, count)
    p = tmp_path / name
    p.write_text("\n\n".join(blocks))
    return p


@pytest.mark.parametrize("name,old,new,field", [
    ("MAVIC3.srt", "[latitude: 3.41531]", "[latitude: 3.4x531]", "latitude"),
    ("MAVIC3.srt", "[latitude: 3.41531]", "[latitude: nan]", "latitude"),
    ("MAVIC3.srt", "[longitude: -3.37440]", "[longitude: -183.37440]", "longitude"),
    ("m2zoom.SRT", "[altitude: 213.983002]", "[altitude: high]", "altitude"),
    ("mavic_pro.SRT", "GPS(149.0251,-20.2533,16)", "GPS(149.0251,-120.2533,16)", "latitude"),
    ("mavic_pro.SRT", "GPS(149.0251,-20.2533,16)", "GPS(149.0251,-20.2533,x)", "GPS satellites"),
    ("p4_rtk.SRT", "G.PRY (-24.4°", "G.PRY (abc°", "G.PRY pitch"),
    ("mavic_pro.SRT", "GPS(149.0251,-20.2533,16) BAROMETER:1.9", "BAROMETER:1.9", "latitude/longitude"),
])
def test_bad_field_names_file_block_and_field(tmp_path, name, old, new, field):
    p = _edit(tmp_path, name, old, new)
    with pytest.raises(FormatError) as e:
        read_telemetry(p)
    msg = str(e.value)
    assert str(p) in msg and "block 2" in msg and f"'{field}'" in msg


def test_garbled_cue_time(tmp_path, caplog):
    text = (SRT / "p4_rtk.SRT").read_text()
    p = tmp_path / "cue.srt"
    p.write_text(text.replace("00:00:02,000 --> 00:00:03,000", "00:00:0x,000 --> 00:00:03,000"))
    with pytest.raises(FormatError, match=r"line 10: field 'cue time'"):
        read_telemetry(p)
    p.write_text(text + "6\n00:00:05,000 --> 00:0")  # the file ends inside the next cue
    with caplog.at_level(logging.WARNING, logger="sitelens.io.telemetry"):
        assert len(read_telemetry(p)) == 5
    assert any("cut-off cue" in m for m in caplog.messages)


def test_legacy_lat_lon_order_is_checked_against_home(caplog, tmp_path):
    # mavic_pro_buggy flies at 42.47 N, 1.22 W: both orders are valid coordinates, only HOME tells them apart
    text = (SRT / "mavic_pro_buggy.SRT").read_text().replace("GPS(-1.2218,42.4668,", "GPS(42.4668,-1.2218,")
    p = tmp_path / "swapped.SRT"
    p.write_text(text)
    with caplog.at_level(logging.WARNING, logger="sitelens.io.telemetry"):
        tel = read_telemetry(p)
    assert tel[0].lat == pytest.approx(42.4668) and tel[0].lon == pytest.approx(-1.2218)
    assert any("latitude-first" in m for m in caplog.messages)


def test_empty_and_non_telemetry_files(tmp_path):
    p = tmp_path / "empty.SRT"
    p.write_text("")
    with pytest.raises(FormatError, match="empty"):
        read_telemetry(p)
    p.write_text("\n \n")
    with pytest.raises(FormatError, match="empty"):
        read_telemetry(p)
    p.write_text("hello world\n")
    with pytest.raises(FormatError, match="neither"):
        read_telemetry(p)
    p.write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4)
    with pytest.raises(FormatError, match="not a text file|neither"):
        read_telemetry(p)
    with pytest.raises(FormatError, match="cannot read"):
        read_telemetry(tmp_path / "nope.srt")


def test_csv_round_trip_and_extra_columns(tmp_path):
    recs = [TelemetryRecord(t_s=i / 30, frame=i, lat=47.0 + i * 1e-6, lon=8.0, abs_alt_m=420.5, rel_alt_m=20.5,
                            gimbal_yaw_deg=90.0, gimbal_pitch_deg=-10.0, gimbal_roll_deg=0.0) for i in range(3)]
    p = tmp_path / "flight.csv"
    write_csv(recs, p)
    assert p.read_text().splitlines()[0].startswith(",".join(CSV_COLUMNS))
    tel = read_telemetry(p)
    assert [r.frame for r in tel] == [0, 1, 2]
    assert tel[2].lat == pytest.approx(47.000002) and tel[1].gimbal_pitch_deg == -10.0 and tel[1].drone_yaw_deg is None
    p.write_text("lon,lat,t_s,speed\n8.0,47.0,0.0,3.2\n8.0,47.1,1.0,3.3\n")
    tel = read_telemetry(p)
    assert tel[1].lat == 47.1 and tel[1].abs_alt_m is None and tel[1].frame is None
    p.write_text("frame,lat,lon\n0,47.0,8.0\n30,47.1,8.0\n")
    with pytest.raises(FormatError, match="fps"):
        read_telemetry(p)
    assert read_telemetry(p, fps=30.0)[1].t_s == 1.0


@pytest.mark.parametrize("text,match", [
    ("t_s,lat\n0,47\n", "missing column 'lon'"),
    ("lat,lon\n47,8\n", "'t_s' or a 'frame'"),
    ("t_s,lat,lon\n0,47,8\n1,abc,8\n", "line 3: field 'lat': not a number"),
    ("t_s,lat,lon\n0,47,8\n1,nan,8\n", "line 3: field 'lat': not a finite"),
    ("t_s,lat,lon\n0,47,8\n1,97,8\n", "line 3: field 'lat': latitude 97.0 is outside"),
    ("t_s,lat,lon\n0,47,-181\n", "line 2: field 'lon'"),
    ("t_s,lat,lon\n0,,8\n", "line 2: field 'lat': empty"),
    ("t_s,lat,lon\n0,47,\n", "line 2: field 'lon': empty"),   # one coordinate without the other
    ("t_s,lat,lon\n0,,\n1,,,\n", "line 3: more cells"),        # a no-fix row, then a bad one
    ("t_s,lat,lon,abs_alt_m\n0,47,8,400\n0.5,47.1\n1,47.2,8,401\n", "line 3: 2 cells, but the header has 4"),
    ("t_s,lat,lon\n0.5\n", "line 2: 1 cells, but the header has 3"),   # not taken for a no-fix row
    ("t_s,lat,lon\n0,47,8\n1,\"47.1,8\n" + "2,47.2,8\n" * 20000, r'line \d+: not CSV the reader can split .*"'),
    ("t_s,lat,lon\n", "no telemetry rows"),
])
def test_bad_csv(tmp_path, text, match):
    p = tmp_path / "t.csv"
    p.write_text(text)
    with pytest.raises(FormatError, match=match) as e:
        read_telemetry(p)
    assert str(p) in str(e.value) and len(str(e.value)) < 300


def test_csv_whose_last_row_is_cut_off_keeps_the_rows_before(tmp_path, caplog):
    """A file cut while being written ends in a short row: dropped with a warning (as SRT's
    cut-off last block is), where a short row anywhere else is refused."""
    p = tmp_path / "t.csv"
    p.write_text("t_s,lat,lon,abs_alt_m\n0,47,8,400\n1,47.1,8.1,401\n2,47.2\n")
    with caplog.at_level(logging.WARNING):
        tel = read_telemetry(p)
    assert [r.t_s for r in tel] == [0.0, 1.0] and tel[1].abs_alt_m == 401.0
    assert "line 4: 2 of the header's 4 cells" in caplog.text


def test_a_long_bad_cell_is_shortened_in_the_message(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("t_s,lat,lon\n0,47,8\n1,\"" + "x" * 5000 + "\",8\n")
    with pytest.raises(FormatError, match=r"field 'lat': not a number: 'x+'… \(5000 characters\)") as e:
        read_telemetry(p)
    assert len(str(e.value)) < 200


@pytest.mark.skipif(not DATA.is_dir(), reason="shared data set dji_srt_telemetry not present")
def test_every_real_file_in_the_data_set():
    counts = {}
    for p in sorted(DATA.iterdir()):
        if p.suffix.lower() == ".srt":
            tel = read_telemetry(p)
            counts[p.name] = (len(tel), sum(r.has_position for r in tel))
            for r in tel:
                assert r.lat is None or (abs(r.lat) <= 90 and abs(r.lon) <= 180 and math.isfinite(r.lat))
    # block counts from the data set's SOURCE.md; broken_incomplete loses its cut-off 20th block
    assert counts["MAVIC3.srt"] == (12318, 12318) and counts["m2zoom.SRT"] == (7113, 7113)
    assert counts["matrice_300.srt"][0] == 381 and counts["mavic_pro.SRT"][0] == 468
    assert counts["mavic_pro_buggy.SRT"] == (546, 530) and counts["mavic_air.SRT"] == (2, 0)
    assert counts["p4_rtk.SRT"][0] == 55 and counts["broken_incomplete.SRT"][0] == 19
    assert len(counts) == 14
