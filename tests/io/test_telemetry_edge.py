"""Telemetry edge cases: files cut off inside a number or a character, and CSV round trips."""
import logging
from datetime import datetime
from pathlib import Path

import pytest

from sitelens.errors import FormatError
from sitelens.io.telemetry import CSV_COLUMNS, TelemetryRecord, read_telemetry, write_csv

SRT = Path(__file__).resolve().parents[1] / "fixtures" / "srt"


@pytest.mark.parametrize("name,label", [
    ("mavic_mini.SRT", "H 2"),          # H 200.70m → "H 2" read 2.0 m
    ("p4_rtk.SRT", "H 8"),              # H 85.80m
    ("mavic_pro.SRT", "BAROMETER:1"),   # BAROMETER:1.9
    ("old_format.SRT", "Hb:1"),         # Hb:1.9 Hs:1.9
    ("matrice_300.srt", "BAROMETER:4"),  # BAROMETER:4.1M
    ("mavic_air.SRT", "2018-02-19 08:04:51,"),  # 08:04:51,305,846 → 08:04:51.000
])
def test_file_cut_inside_the_last_number_drops_that_block(tmp_path, caplog, name, label):
    raw = (SRT / name).read_bytes()
    full = read_telemetry(SRT / name)
    p = tmp_path / name
    p.write_bytes(raw[: raw.rindex(label.encode()) + len(label)])
    with caplog.at_level(logging.WARNING, logger="sitelens.io.telemetry"):
        cut = read_telemetry(p)
    assert cut.records == full.records[: len(full) - 1]
    assert any(f"block {len(full)}" in m and "cut off" in m for m in caplog.messages)


def test_complete_last_block_without_a_final_newline_is_kept(tmp_path):
    # p4p_sample ends "V.S 0.00m/s " without a newline; the start of a next block after the blank line is not a value
    full = read_telemetry(SRT / "mavic_mini.SRT")
    text = (SRT / "mavic_mini.SRT").read_text()
    p = tmp_path / "m.SRT"
    for tail in ("", "6", "6\n00:00:0", "\n6"):
        p.write_text(text + tail)
        assert read_telemetry(p).records == full.records, repr(tail)
    assert len(read_telemetry(SRT / "p4p_sample.SRT")) == 5


def test_file_cut_inside_a_utf8_character_keeps_the_complete_blocks(tmp_path, caplog):
    raw = (SRT / "p4_rtk.SRT").read_bytes()
    full = read_telemetry(SRT / "p4_rtk.SRT")
    p = tmp_path / "p4.SRT"
    p.write_bytes(raw[: raw.rindex("°".encode()) + 1])  # half of the last '°'
    with caplog.at_level(logging.WARNING, logger="sitelens.io.telemetry"):
        cut = read_telemetry(p)
    assert cut.records == full.records[: len(full) - 1]
    assert any("UTF-8" in m for m in caplog.messages)


def test_only_block_cut_inside_a_number_is_an_error(tmp_path):
    p = tmp_path / "one.SRT"
    p.write_text("1\n00:00:00,000 --> 00:00:01,000\nF/2.8, SS 30.15, ISO 260, EV -1.7, GPS (-121.7458, 48.0771, 17), "
                 "D 221.21m, H 20")
    with pytest.raises(FormatError, match=r"one\.SRT: no complete telemetry block"):
        read_telemetry(p)


def test_no_fix_records_round_trip_through_csv(tmp_path):
    tel = read_telemetry(SRT / "mavic_air.SRT")  # no GPS fix: lat/lon None
    assert not any(r.has_position for r in tel)
    p = tmp_path / "air.csv"
    write_csv(tel, p)
    back = read_telemetry(p)
    assert back.records == tel.records
    assert back[0].frame == 1 and back[0].timestamp == datetime(2018, 2, 19, 8, 4, 51, 265847)


def test_every_field_round_trips_through_csv(tmp_path):
    recs = [TelemetryRecord(t_s=0.5 * i, frame=i, lat=-34.2 + 1e-6 * i, lon=-58.85, abs_alt_m=None, rel_alt_m=85.8,
                            gimbal_yaw_deg=110.4, gimbal_pitch_deg=-24.4, gimbal_roll_deg=0.0, drone_yaw_deg=110.1,
                            drone_pitch_deg=2.7, drone_roll_deg=-7.0, focal_len_mm=24.0,
                            timestamp=datetime(2022, 8, 7, 13, 40, 40, 774808), home_lat=-34.23, home_lon=-58.84)
            for i in range(3)]
    recs.append(TelemetryRecord(t_s=2.0, lat=None, lon=-58.85))  # half a position is no position
    p = tmp_path / "all.csv"
    write_csv(recs, p)
    assert p.read_text().splitlines()[0].startswith(",".join(CSV_COLUMNS))
    back = read_telemetry(p)
    assert back.records[:3] == tuple(recs[:3])
    assert back[3] == TelemetryRecord(t_s=2.0)


def test_csv_no_fix_row_between_fixes(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("t_s,lat,lon\n0,47.0,8.0\n1,,\n2,47.1,8.0\n")
    tel = read_telemetry(p)
    assert [r.has_position for r in tel] == [True, False, True] and tel[1].lat is None and tel[1].lon is None


@pytest.mark.parametrize("text, match", [
    # two logs joined: sorted, they made a flight between two sites 11 km apart
    ("t_s,lat,lon\n0,52.5,13.4\n1,52.5,13.4\n2,52.5,13.4\n0.5,52.6,13.5\n1.5,52.6,13.5\n",
     r"line 5: time 0.5 s is before the row before it \(2 s\): two logs joined"),
    ("t_s,lat,lon\n0,10,8\n1,10,8\n1,10.1,8\n", r"line 4: the same time as the row before it \(1 s\) 11061 m from it"),
    ("t_s,lat,lon,lat\n0,10,8,55\n", r"line 1: column 'lat' given more than once"),
    ("\n\nt_s,lat\n0,10\n", r"line 3: missing column 'lon' \(header: t_s,lat\)"),
])
def test_a_csv_log_out_of_order_or_with_a_column_twice_is_refused(tmp_path, text, match):
    p = tmp_path / "log.csv"
    p.write_text(text)
    with pytest.raises(FormatError, match=match):
        read_telemetry(p)


def test_a_csv_after_blank_lines_and_with_a_repeated_row_reads(tmp_path):
    p = tmp_path / "log.csv"
    p.write_text("\n\nt_s,lat,lon\n0,10,8\n1,10,8\n1,10.0000001,8\n1,,\n2,10,9\n")   # a coarse time column
    t = read_telemetry(p)
    assert [r.t_s for r in t] == [0, 1, 1, 1, 2]
    p.write_text("\nt_s,lat,lon\n0,10,8\n1,10\n2,10,8\n")
    with pytest.raises(FormatError, match=r"line 4: 2 cells"):     # lines as the file numbers them
        read_telemetry(p)
