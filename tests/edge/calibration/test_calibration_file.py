"""The calibration file: schema checks, atomic save with backup, default location."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from edge.calibration import file as calfile
from edge.calibration.file import (
    Calibration,
    CalibrationFileError,
    Measurement,
    backup_path,
    default_calibration_path,
    load_calibration,
    save_calibration,
)


def make(unit: str = "PTZ-0001", hfov: float = 61.0) -> Calibration:
    return Calibration(
        unit_id=unit,
        camera={"hfov_deg": hfov, "width_px": 640, "height_px": 480, "zoom_table": [[0, 1.0], [500, 6.0]]},
        soft_limits={
            "pan": {"min": -100.0, "max": 100.0},
            "tilt": {"min": -30.0, "max": 40.0},
            "zoom": {"min": 0.0, "max": 500.0},
        },
        firmware={"identity": "Grbl 1.1h", "bridge": "grbl", "port": "sim://"},
        backlash={"pan_deg": 0.3, "tilt_deg": 0.0},
        measurements={"hfov_deg": Measurement(hfov, 0.05, "deg", 9)},
        zoom_samples=[{"zoom_units": 0.0, "magnification": 1.0}],
    )


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    path = save_calibration(make(), tmp_path / "sub" / "calibration.json")
    loaded = load_calibration(path)
    assert loaded.to_dict() == make().to_dict() | {"date": loaded.date}
    assert loaded.measurements["hfov_deg"] == Measurement(61.0, 0.05, "deg", 9)
    assert loaded.limits().tilt.max == 40.0
    assert loaded.camera_model().hfov_deg == 61.0


def test_second_save_keeps_the_previous_file_as_backup(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(make(hfov=60.0), path)
    save_calibration(make(hfov=62.0), path)
    assert load_calibration(path).camera["hfov_deg"] == 62.0
    assert load_calibration(backup_path(path)).camera["hfov_deg"] == 60.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json", "calibration.json.bak"]


def test_interrupted_save_leaves_the_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = save_calibration(make(hfov=60.0), tmp_path / "calibration.json")
    before = path.read_bytes()
    real_replace = os.replace

    def interrupted(src: str, dst: str) -> None:
        if Path(dst) == path:
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(calfile.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_calibration(make(hfov=70.0), path)
    assert path.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]


def test_an_invalid_calibration_is_never_written(tmp_path: Path) -> None:
    path = save_calibration(make(), tmp_path / "calibration.json")
    bad = make()
    bad.soft_limits["pan"] = {"min": 10.0, "max": -10.0}
    with pytest.raises(CalibrationFileError, match="soft_limits"):
        save_calibration(bad, path)
    assert load_calibration(path).soft_limits["pan"]["min"] == -100.0


def test_unwritable_location_names_the_file(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    with pytest.raises(CalibrationFileError, match=r"not-a-dir.*--out"):
        save_calibration(make(), blocker / "calibration.json")


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("{not json", "not valid JSON"),
        ("[]", "must be a JSON object"),
        (json.dumps(make().to_dict() | {"format": "other"}), "'format'"),
        (json.dumps(make().to_dict() | {"version": 99}), "'version'"),
        (json.dumps(make().to_dict() | {"unit_id": ""}), "'unit_id'"),
        (json.dumps(make().to_dict() | {"camera": 3}), "'camera'"),
        (json.dumps(make().to_dict() | {"backlash": {"pan_deg": -1}}), "backlash.pan_deg"),
        (
            json.dumps(make().to_dict() | {"measurements": {"hfov_deg": {"value": 1}}}),
            "measurements.hfov_deg",
        ),
        (json.dumps(make().to_dict() | {"soft_limits": {"pan": {"min": 5, "max": 1}}}), "soft_limits"),
        (json.dumps(make().to_dict() | {"camera": {"hfov_deg": 200}}), "'camera' is invalid.*hfov_deg"),
        (json.dumps(make().to_dict() | {"camera": {"zoom_table": [[0, 1], [9, 0.5]]}}), "zoom table"),
    ],
)
def test_malformed_files_name_the_file_and_key(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(content)
    with pytest.raises(CalibrationFileError, match=match) as info:
        load_calibration(path)
    assert str(path) in str(info.value)


def test_missing_file_says_how_to_make_one(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match="eyevla-edge calibrate"):
        load_calibration(tmp_path / "nope.json")


def test_default_location_prefers_systemd_state_directory(tmp_path: Path) -> None:
    env = {"STATE_DIRECTORY": f"{tmp_path}/state:{tmp_path}/other", "XDG_DATA_HOME": str(tmp_path / "xdg")}
    assert default_calibration_path(env) == tmp_path / "state" / "calibration.json"
    assert default_calibration_path({"XDG_DATA_HOME": str(tmp_path / "xdg")}) == (
        tmp_path / "xdg" / "eyevla-edge" / "calibration.json"
    )
    assert default_calibration_path({}).name == "calibration.json"
