"""Tests for physiopose.io: landmark tables and JSON, OpenSim TRC/MOT, intrinsics and bone-ratio files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from physiopose import io
from physiopose.engine.bones import BoneRatioState
from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import LANDMARK_NAMES

T = 5
FPS = 30.0
GAP = 2  # frame with no person


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture
def time_s() -> np.ndarray:
    return np.arange(T) / FPS


@pytest.fixture
def arrays(time_s: np.ndarray) -> dict[str, np.ndarray]:
    """Landmarks for T frames with frame GAP empty (NaN rows), plus refined outputs."""
    rng = np.random.default_rng(7)
    normalized = rng.random((T, 33, 3))
    world = rng.normal(scale=0.5, size=(T, 33, 3))
    refined = world + 0.01
    camera = world + np.array([0.0, 0.0, 3.0])
    visibility = rng.random((T, 33))
    for a in (normalized, world, refined, camera):
        a[GAP] = np.nan
    visibility[GAP] = np.nan
    return {
        "time_s": time_s,
        "normalized": normalized,
        "world": world,
        "refined": refined,
        "refined_camera": camera,
        "visibility": visibility,
    }


@pytest.fixture
def table(arrays: dict[str, np.ndarray]):
    return io.landmarks_to_frame(
        arrays["time_s"],
        {
            "blazepose_normalized": arrays["normalized"],
            "blazepose_world": arrays["world"],
            "refined": arrays["refined"],
        },
        arrays["visibility"],
    )


@pytest.fixture
def sequence(arrays: dict[str, np.ndarray]) -> io.LandmarkSequence:
    return io.LandmarkSequence(
        time_s=arrays["time_s"],
        normalized=arrays["normalized"],
        world=arrays["world"],
        visibility=arrays["visibility"],
        fps=FPS,
        refined=arrays["refined"],
        refined_camera=arrays["refined_camera"],
        width=1280,
        height=720,
    )


def _mp_landmarks(rng: np.random.Generator, presence: bool = False) -> list[dict[str, float]]:
    out = []
    for _ in range(33):
        d = {
            "x": float(rng.random()),
            "y": float(rng.random()),
            "z": float(rng.random()),
            "visibility": float(rng.random()),
        }
        if presence:
            d["presence"] = 0.9
        out.append(d)
    return out


@pytest.fixture
def mediapipe_dump(tmp_path: Path) -> Path:
    """A bare MediaPipe-style list: timestamp_ms, 'landmarks'/'world_landmarks', frame 1 without a person."""
    rng = np.random.default_rng(3)
    frames = [
        {"timestamp_ms": 0, "landmarks": _mp_landmarks(rng, True), "world_landmarks": _mp_landmarks(rng)},
        {"timestamp_ms": 40, "landmarks": [], "world_landmarks": []},
        {"timestamp_ms": 80, "landmarks": _mp_landmarks(rng), "world_landmarks": _mp_landmarks(rng)},
        {"timestamp_ms": 120},
    ]
    p = tmp_path / "dump.json"
    p.write_text(json.dumps(frames))
    return p


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------------------------------------ long tables


def test_table_has_exact_columns(table) -> None:
    assert list(table.columns) == ["frame", "time_s", "landmark", "name", "source", "x", "y", "z", "visibility"]


def test_table_has_one_row_per_frame_landmark_source(table) -> None:
    assert len(table) == T * 33 * 3


def test_table_names_follow_mediapipe_indices(table) -> None:
    rows = table[(table.frame == 0) & (table.source == "blazepose_world")]
    assert list(rows.name) == list(LANDMARK_NAMES)
    assert rows.set_index("landmark").loc[11, "name"] == "left_shoulder"


def test_table_keeps_gap_rows_as_nan(table) -> None:
    gap = table[table.frame == GAP]
    assert len(gap) == 33 * 3
    assert gap[["x", "y", "z"]].isna().all().all()


def test_table_rejects_unknown_source(arrays) -> None:
    with pytest.raises(ValueError, match="unknown landmark source 'openpose'"):
        io.landmarks_to_frame(arrays["time_s"], {"openpose": arrays["world"]})


def test_table_rejects_wrong_landmark_shape(arrays) -> None:
    with pytest.raises(ValueError, match=r"'blazepose_world' must have shape \(5, 33, 3\)"):
        io.landmarks_to_frame(arrays["time_s"], {"blazepose_world": arrays["world"][:, :17]})


def test_table_rejects_non_increasing_time(arrays) -> None:
    t = arrays["time_s"].copy()
    t[3] = t[2]
    with pytest.raises(ValueError, match="strictly increasing"):
        io.landmarks_to_frame(t, {"blazepose_world": arrays["world"]})


def test_table_visibility_per_source(arrays) -> None:
    df = io.landmarks_to_frame(
        arrays["time_s"],
        {"blazepose_world": arrays["world"], "refined": arrays["refined"]},
        {"blazepose_world": arrays["visibility"]},
    )
    assert df[df.source == "refined"].visibility.isna().all()
    assert df[(df.source == "blazepose_world") & (df.frame == 0)].visibility.tolist() == pytest.approx(
        arrays["visibility"][0].tolist()
    )


@pytest.mark.parametrize("suffix", [".parquet", ".csv", ".json"])
def test_round_trip_preserves_landmarks_and_gaps(tmp_path, table, arrays, suffix) -> None:
    path = io.write_landmarks(tmp_path / f"lm{suffix}", table)
    seq = io.read_landmarks(path)
    np.testing.assert_array_equal(seq.time_s, arrays["time_s"])
    np.testing.assert_array_equal(seq.normalized, arrays["normalized"])
    np.testing.assert_array_equal(seq.world, arrays["world"])
    np.testing.assert_array_equal(seq.refined, arrays["refined"])
    np.testing.assert_array_equal(seq.visibility, arrays["visibility"])
    assert np.isnan(seq.world[GAP]).all() and seq.n_frames == T


@pytest.mark.parametrize("suffix", [".parquet", ".csv", ".json"])
def test_round_trip_keeps_image_size(tmp_path, table, suffix) -> None:
    seq = io.read_landmarks(io.write_landmarks(tmp_path / f"lm{suffix}", table, width=1920, height=1080))
    assert (seq.width, seq.height) == (1920, 1080)


@pytest.mark.parametrize("suffix", [".parquet", ".csv", ".json"])
def test_round_trip_of_sequence_keeps_refined_camera(tmp_path, sequence, arrays, suffix) -> None:
    seq = io.read_landmarks(io.write_landmarks(tmp_path / f"lm{suffix}", sequence))
    np.testing.assert_array_equal(seq.refined_camera, arrays["refined_camera"])


def test_write_from_arrays_mapping(tmp_path, arrays) -> None:
    data = {
        "time_s": arrays["time_s"],
        "blazepose_normalized": arrays["normalized"],
        "blazepose_world": arrays["world"],
        "visibility": arrays["visibility"],
    }
    seq = io.read_landmarks(io.write_landmarks(tmp_path / "lm.parquet", data))
    np.testing.assert_array_equal(seq.world, arrays["world"])


def test_read_estimates_fps_from_time(tmp_path, table) -> None:
    seq = io.read_landmarks(io.write_landmarks(tmp_path / "lm.csv", table))
    assert seq.fps == pytest.approx(FPS)


def test_read_without_refined_rows_gives_none(tmp_path, table) -> None:
    df = table[table.source != "refined"]
    seq = io.read_landmarks(io.write_landmarks(tmp_path / "lm.parquet", df))
    assert seq.refined is None and seq.refined_camera is None


def test_read_csv_without_metadata_line(tmp_path, table) -> None:
    p = tmp_path / "plain.csv"
    table.to_csv(p, index=False)
    seq = io.read_landmarks(p)
    assert seq.width is None and seq.n_frames == T


def _set(column: str, row: int, value):
    def corrupt(df):
        df = df.copy()
        df.loc[df.index[row], column] = value
        return df

    return corrupt


def _duplicate_row(df):
    import pandas as pd

    return pd.concat([df, df.iloc[[5]]])


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (
            lambda df: df.rename(columns={"visibility": "vis"}),
            r"wrong columns \(missing \['visibility'\]; unexpected \['vis'\]\)",
        ),
        (_set("source", 0, "openpose"), "unknown source 'openpose'"),
        (_set("landmark", 0, 33), "landmark index 33 out of range 0..32"),
        (_duplicate_row, "duplicated row for frame 0, landmark 5, source 'blazepose_normalized'"),
        (_set("name", 11, "right_shoulder"), "landmark 11 is named 'right_shoulder', expected 'left_shoulder'"),
        (lambda df: df[df.source != "blazepose_world"], "no rows with source 'blazepose_world'"),
    ],
    ids=["wrong-columns", "unknown-source", "index-out-of-range", "duplicated-row", "wrong-name", "no-world-rows"],
)
def test_read_rejects_a_bad_table_naming_the_problem(tmp_path, table, corrupt, message) -> None:
    p = tmp_path / "bad.csv"
    corrupt(table).to_csv(p, index=False)
    with pytest.raises(ValueError, match=message):
        io.read_landmarks(p)


def test_error_messages_are_one_line(tmp_path, table) -> None:
    p = tmp_path / "bad.csv"
    table.drop(columns=["z"]).to_csv(p, index=False)
    with pytest.raises(ValueError) as err:
        io.read_landmarks(p)
    assert "\n" not in str(err.value)


def test_read_missing_file(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="landmark file not found"):
        io.read_landmarks(tmp_path / "nope.parquet")


def test_unsupported_suffix(tmp_path, table) -> None:
    with pytest.raises(ValueError, match=r"unsupported landmark file suffix '\.xlsx'"):
        io.write_landmarks(tmp_path / "lm.xlsx", table)


def test_write_validates_table(tmp_path, table) -> None:
    with pytest.raises(ValueError, match="wrong columns"):
        io.write_landmarks(tmp_path / "lm.parquet", table.drop(columns=["name"]))


# ------------------------------------------------------------------------------------------------ JSON


def test_json_reads_mediapipe_list(mediapipe_dump) -> None:
    seq = io.read_landmarks(mediapipe_dump)
    raw = json.loads(mediapipe_dump.read_text())
    assert seq.n_frames == 4
    np.testing.assert_allclose(seq.time_s, [0.0, 0.04, 0.08, 0.12])
    assert seq.normalized[2, 5, 1] == raw[2]["landmarks"][5]["y"]
    assert seq.visibility[0, 7] == raw[0]["landmarks"][7]["visibility"]
    assert seq.world[0, 3, 2] == raw[0]["world_landmarks"][3]["z"]


def test_json_empty_or_missing_landmarks_are_nan_rows(mediapipe_dump) -> None:
    seq = io.read_landmarks(mediapipe_dump)
    assert np.isnan(seq.normalized[[1, 3]]).all() and np.isnan(seq.world[[1, 3]]).all()
    assert np.isnan(seq.visibility[[1, 3]]).all()


def test_json_estimates_fps(mediapipe_dump) -> None:
    assert io.read_landmarks(mediapipe_dump).fps == pytest.approx(25.0)


def test_json_wrapper_with_fps_and_no_times(tmp_path) -> None:
    rng = np.random.default_rng(0)
    frames = [{"pose_landmarks": _mp_landmarks(rng), "pose_world_landmarks": _mp_landmarks(rng)} for _ in range(3)]
    p = _write(tmp_path, "w.json", json.dumps({"fps": 50, "width": 640, "height": 480, "frames": frames}))
    seq = io.read_landmarks_json(p)
    np.testing.assert_allclose(seq.time_s, [0.0, 0.02, 0.04])
    assert (seq.width, seq.height, seq.fps) == (640, 480, pytest.approx(50.0))


def test_json_takes_first_pose_of_multi_pose_lists(tmp_path) -> None:
    rng = np.random.default_rng(1)
    first, second = _mp_landmarks(rng), _mp_landmarks(rng)
    frame = {"time_s": 0.0, "pose_landmarks": [first, second], "pose_world_landmarks": [first, second]}
    seq = io.read_landmarks_json(_write(tmp_path, "m.json", json.dumps([frame])))
    assert seq.normalized[0, 0, 0] == first[0]["x"]


def test_json_missing_visibility_reads_as_one(tmp_path) -> None:
    lms = [{"x": 0.1, "y": 0.2, "z": 0.3} for _ in range(33)]
    seq = io.read_landmarks_json(_write(tmp_path, "v.json", json.dumps([{"time_s": 0, "landmarks": lms}])))
    assert np.all(seq.visibility[0] == 1.0)


def test_json_written_is_strict_json(tmp_path, sequence) -> None:
    p = io.write_landmarks_json(tmp_path / "out.json", sequence)

    def reject(token: str) -> None:
        raise AssertionError(f"non-standard JSON constant {token}")

    doc = json.loads(p.read_text(), parse_constant=reject)
    assert doc["frames"][GAP]["pose_landmarks"] == []
    assert set(doc["frames"][0]) == {
        "frame",
        "time_s",
        "pose_landmarks",
        "pose_world_landmarks",
        "refined_world_landmarks",
        "refined_camera_landmarks",
    }
    assert (doc["width"], doc["height"], doc["fps"]) == (1280, 720, FPS)


def test_json_isolated_nan_written_as_null(tmp_path, sequence) -> None:
    sequence.world[0, 4] = np.nan
    p = io.write_landmarks_json(tmp_path / "out.json", sequence)
    lm = json.loads(p.read_text())["frames"][0]["pose_world_landmarks"][4]
    assert (lm["x"], lm["y"], lm["z"]) == (None, None, None)
    assert np.isnan(io.read_landmarks_json(p).world[0, 4]).all()


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"fps": 30}, "must have a 'frames' list"),
        ("hello", "'frames' must be a list"),
        ([], "no frames"),
        ([3], "frame 0 must be an object"),
        ([{"landmarks": []}], "frame 0 has neither 'time_s' nor 'timestamp_ms'"),
        ([{"time_s": 0, "landmarks": [{"x": 0, "y": 0, "z": 0}] * 17}], "has 17 landmarks, expected 33"),
        ([{"time_s": 0, "landmarks": [{"x": 0, "y": 0}] * 33}], r"landmarks\[0\] has no 'z'"),
        ([{"time_s": 0, "landmarks": [{"x": "a", "y": 0, "z": 0}] * 33}], "must be a number or null"),
        ([{"time_s": 0, "landmarks": {"x": 0}}], "must be a list of 33 landmarks"),
        ([{"time_s": 0}], "no frame has 'pose_landmarks'"),
        ([{"time_s": 1, "landmarks": []}, {"time_s": 0.5, "landmarks": []}], "strictly increasing"),
    ],
)
def test_json_rejects_bad_structure(tmp_path, doc, message) -> None:
    p = _write(tmp_path, "bad.json", json.dumps(doc))
    with pytest.raises(ValueError, match=message):
        io.read_landmarks_json(p)


def test_json_rejects_invalid_json(tmp_path) -> None:
    with pytest.raises(ValueError, match="is not valid JSON"):
        io.read_landmarks(_write(tmp_path, "bad.json", "[{"))


# ------------------------------------------------------------------------------------------------ TRC


@pytest.fixture
def trc_markers() -> np.ndarray:
    """(3 frames, 2 markers, 3) in BlazePose axes; frame 1 has no person; marker 1 is missing in frame 2."""
    m = np.array(
        [
            [[0.1, 0.2, 0.3], [1.0, -0.5, 2.0]],
            [[np.nan] * 3, [np.nan] * 3],
            [[0.25, 0.5, -0.75], [np.nan] * 3],
        ]
    )
    return m


@pytest.fixture
def trc_time() -> np.ndarray:
    return np.array([0.0, 0.04, 0.08])


def test_trc_header_lines_exact(tmp_path, trc_time, trc_markers) -> None:
    p = io.write_trc(tmp_path / "walk.trc", trc_time, trc_markers, ["LHip", "RHip"])
    lines = p.read_text().split("\n")
    expected = [
        "PathFileType\t4\t(X/Y/Z)\twalk.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        "25\t25\t3\t2\tm\t25\t1\t3",
        "Frame#\tTime\tLHip\t\t\tRHip\t\t\t",
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\t",
        "",
    ]
    assert lines[:6] == expected


def test_trc_data_lines_exact(tmp_path, trc_time, trc_markers) -> None:
    p = io.write_trc(tmp_path / "walk.trc", trc_time, trc_markers, ["LHip", "RHip"])
    lines = p.read_text().split("\n")
    assert lines[6:] == [
        "1\t0.0\t0.1\t-0.2\t-0.3\t1.0\t0.5\t-2.0\t",
        "2\t0.04\t\t\t\t\t\t\t",
        "3\t0.08\t0.25\t-0.5\t0.75\t\t\t\t",
        "",
    ]


def test_trc_rows_have_full_field_count_for_opensim_tokenizer(tmp_path, trc_time, trc_markers) -> None:
    """OpenSim splits rows on tabs, keeping empty fields but dropping what follows the last tab."""
    p = io.write_trc(tmp_path / "walk.trc", trc_time, trc_markers, ["LHip", "RHip"])
    for line in p.read_text().split("\n")[6:-1]:
        fields = line.split("\t")
        if fields[-1] == "":
            fields = fields[:-1]
        assert len(fields) == 2 + 3 * 2


def test_trc_axis_conversion_on_known_point() -> None:
    np.testing.assert_array_equal(io.BLAZEPOSE_TO_OPENSIM @ np.array([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    assert np.linalg.det(io.BLAZEPOSE_TO_OPENSIM) == pytest.approx(1.0)  # a rotation: stays right-handed


def test_trc_point_below_hips_has_negative_opensim_y(tmp_path) -> None:
    """An ankle 0.9 m below the hips (BlazePose y down = +0.9) is at Y = -0.9 in OpenSim's Y-up frame."""
    p = io.write_trc(tmp_path / "a.trc", np.array([0.0]), np.array([[[0.1, 0.9, 0.2]]]), ["ankle"], data_rate=30)
    assert p.read_text().split("\n")[6] == "1\t0.0\t0.1\t-0.9\t-0.2\t"


def test_trc_rate_from_jittery_times_is_rounded(tmp_path) -> None:
    t = np.array([0.0, 1 / 30, 2 / 30 + 1e-15])
    p = io.write_trc(tmp_path / "a.trc", t, np.zeros((3, 1, 3)), ["m"])
    assert p.read_text().split("\n")[2] == "30\t30\t3\t1\tm\t30\t1\t3"


def test_trc_without_axis_conversion(tmp_path) -> None:
    p = io.write_trc(
        tmp_path / "a.trc", np.array([0.0]), np.array([[[0.1, 0.9, 0.2]]]), ["m"], data_rate=30, convert_axes=False
    )
    assert p.read_text().split("\n")[6] == "1\t0.0\t0.1\t0.9\t0.2\t"


def test_trc_millimetres(tmp_path) -> None:
    p = io.write_trc(
        tmp_path / "a.trc", np.array([0.0, 0.01]), np.array([[[0.5, 0.0, 0.0]], [[0.25, 0.0, 0.0]]]), ["m"], units="mm"
    )
    lines = p.read_text().split("\n")
    assert lines[2] == "100\t100\t2\t1\tmm\t100\t1\t2"
    assert lines[6] == "1\t0.0\t500.0\t0.0\t0.0\t"


def test_trc_round_trip(tmp_path, trc_time, trc_markers) -> None:
    data = io.read_trc(io.write_trc(tmp_path / "w.trc", trc_time, trc_markers, ["LHip", "RHip"], units="mm"))
    np.testing.assert_allclose(data.markers, trc_markers, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(data.time_s, trc_time)
    assert data.marker_names == ["LHip", "RHip"] and data.units == "mm" and data.data_rate == 25.0
    np.testing.assert_array_equal(data.frame_numbers, [1, 2, 3])


def test_read_trc_pose2sim_style_file(tmp_path) -> None:
    """Hand-written in the layout Pose2Sim/OpenSim produce: no trailing tabs, no blank line, NaN literal."""
    text = (
        "PathFileType\t4\t(X/Y/Z)\tdemo.trc\n"
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
        "60\t60\t2\t2\tm\t60\t0\t2\n"
        "Frame#\tTime\tHip\t\t\tRKnee\n"
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
        "0\t0.0\t0.01\t0.95\t0.02\t0.05\t0.5\t0.1\n"
        "1\t0.016667\tnan\tnan\tnan\t0.06\t0.51\t0.11\n"
    )
    data = io.read_trc(_write(tmp_path, "demo.trc", text), convert_axes=False)
    assert data.marker_names == ["Hip", "RKnee"] and data.markers.shape == (2, 2, 3)
    assert np.isnan(data.markers[1, 0]).all()
    np.testing.assert_array_equal(data.markers[1, 1], [0.06, 0.51, 0.11])


def test_trc_rejects_marker_name_with_space(tmp_path, trc_time, trc_markers) -> None:
    with pytest.raises(ValueError, match="marker name 'left hip' contains whitespace"):
        io.write_trc(tmp_path / "w.trc", trc_time, trc_markers, ["left hip", "RHip"])


def test_trc_rejects_name_count_mismatch(tmp_path, trc_time, trc_markers) -> None:
    with pytest.raises(ValueError, match="got 1 marker names for 2 markers"):
        io.write_trc(tmp_path / "w.trc", trc_time, trc_markers, ["LHip"])


def test_trc_rejects_bad_units(tmp_path, trc_time, trc_markers) -> None:
    with pytest.raises(ValueError, match="units must be one of m, mm, cm"):
        io.write_trc(tmp_path / "w.trc", trc_time, trc_markers, ["a", "b"], units="in")


# ------------------------------------------------------------------------------------------------ MOT


@pytest.fixture
def angles() -> dict[str, np.ndarray]:
    return {"left_knee_flexion": np.array([10.0, 12.5, np.nan]), "right_knee_flexion": np.array([0.0, 1.0, 2.0])}


def test_mot_exact_text(tmp_path, angles) -> None:
    p = io.write_mot(tmp_path / "angles.mot", np.array([0.0, 0.5, 1.0]), angles, name="Coordinates")
    assert p.read_text() == (
        "Coordinates\n"
        "version=1\n"
        "nRows=3\n"
        "nColumns=3\n"
        "inDegrees=yes\n"
        "endheader\n"
        "time\tleft_knee_flexion\tright_knee_flexion\n"
        "0.0\t10.0\t0.0\n"
        "0.5\t12.5\t1.0\n"
        "1.0\tNaN\t2.0\n"
    )


def test_mot_default_name_is_file_stem(tmp_path, angles) -> None:
    p = io.write_mot(tmp_path / "trial_01.mot", np.array([0.0, 0.5, 1.0]), angles)
    assert p.read_text().split("\n")[0] == "trial_01"


def test_mot_in_radians_header(tmp_path, angles) -> None:
    p = io.write_mot(tmp_path / "a.mot", np.array([0.0, 0.5, 1.0]), angles, in_degrees=False)
    assert "inDegrees=no" in p.read_text().split("\n")


def test_mot_round_trip(tmp_path, angles) -> None:
    t = np.array([0.0, 1 / 3, 2 / 3])
    data = io.read_mot(io.write_mot(tmp_path / "a.mot", t, angles))
    np.testing.assert_array_equal(data.time_s, t)
    assert list(data.columns) == list(angles)
    np.testing.assert_array_equal(data.columns["left_knee_flexion"], angles["left_knee_flexion"])
    assert data.in_degrees is True and data.header["nColumns"] == "3"


def test_read_mot_opensim_ik_style_header(tmp_path) -> None:
    text = (
        "Coordinates\n"
        "version=1\n"
        "nRows=2\n"
        "nColumns=3\n"
        "inDegrees=yes\n"
        "\n"
        "Units are S.I. units (second, meters, Newtons, ...)\n"
        "If the header above contains a line with 'inDegrees', this indicates whether rotational values are in "
        "degrees (yes) or radians (no).\n"
        "\n"
        "endheader\n"
        "time\tpelvis_tilt\tknee_angle_r\n"
        "      0.00000000\t     -3.5\t     10.25\n"
        "      0.01000000\t     -3.6\t     11.00\n"
    )
    data = io.read_mot(_write(tmp_path, "ik.mot", text))
    assert data.name == "Coordinates"
    np.testing.assert_array_equal(data.columns["knee_angle_r"], [10.25, 11.0])


def test_mot_rejects_time_label(tmp_path) -> None:
    with pytest.raises(ValueError, match="'time' is reserved"):
        io.write_mot(tmp_path / "a.mot", np.array([0.0]), {"time": np.array([0.0])})


def test_mot_rejects_column_length_mismatch(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"MOT column 'a' must have shape \(2,\)"):
        io.write_mot(tmp_path / "a.mot", np.array([0.0, 1.0]), {"a": np.array([0.0])})


def test_read_mot_without_endheader(tmp_path) -> None:
    with pytest.raises(ValueError, match="no 'endheader' line"):
        io.read_mot(_write(tmp_path, "x.mot", "time\ta\n0\t1\n"))


# ------------------------------------------------------------------------------------------------ intrinsics

POSE2SIM_TOML = """\
[cam_01]
name = "cam_01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1680.0, 0.0, 544.0], [ 0.0, 1681.0, 960.0], [ 0.0, 0.0, 1.0]]
distortions = [ -0.05, 0.1, 0.0, 0.0]
rotation = [ 1.6, -0.4, 0.37]
translation = [ -1.7, 0.7, 1.6]
fisheye = false

[cam_02]
name = "side"
size = [ 1920.0, 1080.0]
matrix = [ [ 1000.0, 0.0, 960.0], [ 0.0, 1000.0, 540.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.0, 0.0, 0.0, 0.0]
rotation = [ 0.0, 0.0, 0.0]
translation = [ 0.0, 0.0, 0.0]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""


@pytest.fixture
def calib_toml(tmp_path) -> Path:
    return _write(tmp_path, "Calib.toml", POSE2SIM_TOML)


def test_intrinsics_json_matrix(tmp_path) -> None:
    p = _write(
        tmp_path, "k.json", json.dumps({"K": [[800, 0, 320], [0, 810, 240], [0, 0, 1]], "width": 640, "height": 480})
    )
    assert io.read_intrinsics(p) == Camera(800.0, 810.0, 320.0, 240.0, 640, 480)


def test_intrinsics_json_focal_and_centre(tmp_path) -> None:
    p = _write(
        tmp_path, "k.json", json.dumps({"fx": 800, "fy": 800, "cx": 320, "cy": 240, "width": 640, "height": 480})
    )
    assert io.read_intrinsics(p) == Camera(800.0, 800.0, 320.0, 240.0, 640, 480)


def test_intrinsics_toml_takes_first_camera(calib_toml) -> None:
    assert io.read_intrinsics(calib_toml) == Camera(1680.0, 1681.0, 544.0, 960.0, 1088, 1920)


def test_intrinsics_toml_size_is_width_then_height(calib_toml) -> None:
    cam = io.read_intrinsics(calib_toml, name="cam_02")
    assert (cam.width, cam.height) == (1920, 1080)


def test_intrinsics_toml_selects_by_name_field(calib_toml) -> None:
    assert io.read_intrinsics(calib_toml, name="side").fx == 1000.0


def test_intrinsics_toml_unknown_name_lists_cameras(calib_toml) -> None:
    with pytest.raises(ValueError, match=r"no camera named 'front'; cameras: cam_01, cam_02 \(name='side'\)"):
        io.read_intrinsics(calib_toml, name="front")


def test_list_cameras_skips_metadata(calib_toml) -> None:
    assert io.list_cameras(calib_toml) == ["cam_01", "cam_02"]


def test_intrinsics_toml_without_camera(tmp_path) -> None:
    with pytest.raises(ValueError, match="no camera table"):
        io.read_intrinsics(_write(tmp_path, "c.toml", "[metadata]\nadjusted = false\n"))


def test_intrinsics_missing_size(tmp_path) -> None:
    p = _write(tmp_path, "k.json", json.dumps({"K": [[800, 0, 320], [0, 800, 240], [0, 0, 1]]}))
    with pytest.raises(ValueError, match="image size missing"):
        io.read_intrinsics(p)


# ------------------------------------------------------------------------------------------------ bone ratios


@pytest.fixture
def state() -> dict:
    return BoneRatioState().to_dict()


def test_bone_ratios_round_trip_into_engine_state(tmp_path) -> None:
    original = BoneRatioState()
    original.ratios[2] = 0.15
    p = io.write_bone_ratios(tmp_path / "ratios.json", original.to_dict(), participant="p01")
    restored = BoneRatioState.from_dict(io.read_bone_ratios(p, "p01"))
    np.testing.assert_allclose(restored.ratios, original.ratios)
    np.testing.assert_allclose(restored.variances, original.variances)


def test_bone_ratios_round_trip(tmp_path, state) -> None:
    p = io.write_bone_ratios(tmp_path / "ratios.json", state)
    assert io.read_bone_ratios(p) == state


def test_bone_ratios_file_holds_many_participants(tmp_path, state) -> None:
    p = tmp_path / "ratios.json"
    io.write_bone_ratios(p, state, participant="p01")
    other = {**state, "n_updates": {**state["n_updates"], "femur": 7}}
    io.write_bone_ratios(p, other, participant="p02")
    assert io.read_bone_ratios(p, "p01") == state and io.read_bone_ratios(p, "p02") == other
    assert io.list_participants(p) == ["p01", "p02"]


def test_bone_ratios_unknown_participant_lists_known(tmp_path, state) -> None:
    p = io.write_bone_ratios(tmp_path / "ratios.json", state, participant="p01")
    with pytest.raises(ValueError, match=r"no bone-ratio state for participant 'p09'; participants: \['p01'\]"):
        io.read_bone_ratios(p, "p09")


def test_bone_ratios_rejects_foreign_json(tmp_path) -> None:
    with pytest.raises(ValueError, match="not a bone-ratio file"):
        io.read_bone_ratios(_write(tmp_path, "x.json", json.dumps({"mean": [1]})))


def test_bone_ratios_rejects_nan(tmp_path, state) -> None:
    with pytest.raises(ValueError, match="not JSON-serialisable with finite numbers"):
        io.write_bone_ratios(tmp_path / "r.json", {**state, "n_updates": float("nan")})


def test_declared_frame_rate_wins_when_the_time_stamps_agree():
    from physiopose.io._common import frame_rate_of

    t = np.arange(60) / 30.0  # 1/median(diff) is 30.000000000000007 in floating point
    assert frame_rate_of(t, 30.0) == 30.0
    assert frame_rate_of(t, 25.0) == pytest.approx(30.0)  # a declared rate the stamps contradict is ignored
    assert frame_rate_of(t[:1], 30.0) == 30.0


# ----------------------------------------------------------------------------------------------------------
# the one recording type and the one JSON codec
# ----------------------------------------------------------------------------------------------------------
def test_json_codec_turns_non_finite_values_into_null() -> None:
    a = np.array([[1.5, np.nan], [np.inf, -2.0]])
    assert io.to_json_list(a) == [[1.5, None], [None, -2.0]]
    assert io.to_json_list(np.array([0.25, 3.0])) == [0.25, 3.0]
    assert io.to_json_scalar(np.float32(0.5)) == 0.5 and io.to_json_scalar(float("-inf")) is None
    doc = io.to_jsonable({"a": np.array([1, 2]), "b": np.array([np.nan]), 3: (np.float64(2.0), np.bool_(True))})
    assert doc == {"a": [1, 2], "b": [None], "3": [2.0, True]}
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc
    from physiopose.service import codec

    assert codec.to_json_list is io.to_json_list and codec.to_json_scalar is io.to_json_scalar


def test_encoded_landmark_json_is_what_the_writer_writes(tmp_path, sequence) -> None:
    path = io.write_landmarks_json(tmp_path / "s.json", sequence)
    assert io.encode_landmarks_json(sequence) == path.read_text()
    back = io.read_landmarks_json(path)
    np.testing.assert_array_equal(back.world, sequence.world)
    with pytest.raises(ValueError, match="needs a LandmarkSequence"):
        io.encode_landmarks_json({"time_s": sequence.time_s})  # type: ignore[arg-type]


def test_synthetic_recording_is_a_landmark_sequence(tmp_path) -> None:
    from physiopose.synthetic import synthetic_recording

    rec = synthetic_recording(n_frames=5, fps=25.0)
    assert isinstance(rec, io.LandmarkSequence)
    np.testing.assert_allclose(rec.time_s, [0.0, 0.04, 0.08, 0.12, 0.16])
    assert (rec.width, rec.height) == (rec.camera.width, rec.camera.height) and rec.detected.all()
    back = io.read_landmarks_json(io.write_landmarks_json(tmp_path / "syn.json", rec))
    np.testing.assert_array_equal(back.normalized, rec.normalized)
    assert back.fps == pytest.approx(25.0)


def test_landmark_sequence_checks_presence_shape(sequence) -> None:
    T = sequence.n_frames
    with pytest.raises(ValueError, match=r"presence must have shape"):
        io.LandmarkSequence(
            sequence.time_s, sequence.normalized, sequence.world, sequence.visibility, presence=np.ones((T, 2))
        )


def test_read_toml_is_the_one_toml_reader(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[cam_a]\nmatrix = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n[metadata]\nadjusted = false\n[b]\nfx = 2.0\n")
    doc = io.read_toml(p)
    assert list(io.camera_tables(doc)) == ["cam_a", "b"]
    with pytest.raises(FileNotFoundError, match="calibration file not found"):
        io.read_toml(tmp_path / "missing.toml")
    p.write_text("[broken")
    with pytest.raises(ValueError, match="is not valid TOML"):
        io.read_toml(p)


@pytest.mark.parametrize(
    ("reader", "name", "text", "error", "message"),
    [
        (io.read_trc, "x.trc", "hello\n", ValueError, "not a TRC file"),
        (io.read_trc, "none.trc", None, FileNotFoundError, "TRC file not found"),
        (
            io.read_intrinsics,
            "k.json",
            json.dumps({"K": [[800, 0], [0, 800]], "width": 640, "height": 480}),
            ValueError,
            r"intrinsic matrix must be 3x3, got shape \(2, 2\)",
        ),
        (io.read_intrinsics, "c.toml", "[cam\nsize = 3", ValueError, "is not valid TOML"),
        (io.read_intrinsics, "none.toml", None, FileNotFoundError, "intrinsics file not found"),
    ],
    ids=["trc-not-trc", "trc-missing", "intrinsics-matrix-shape", "intrinsics-bad-toml", "intrinsics-missing"],
)
def test_readers_reject_bad_files_with_one_clear_line(tmp_path, reader, name, text, error, message) -> None:
    path = tmp_path / name if text is None else _write(tmp_path, name, text)
    with pytest.raises(error, match=message):
        reader(path)


# ------------------------------------------------------------------------------------------------ landmark .npz
def test_npz_round_trip_is_the_same_sequence(tmp_path, sequence) -> None:
    seq = io.LandmarkSequence(
        sequence.time_s, sequence.normalized, sequence.world, sequence.visibility, fps=30.0, width=640,
        height=360, presence=np.linspace(0, 1, sequence.n_frames * 33).reshape(-1, 33), model="m", source="v.mp4",
        elapsed_s=1.5,
    )  # fmt: skip
    seq.save_npz(tmp_path / "sub" / "v.npz")
    back = io.LandmarkSequence.load_npz(tmp_path / "sub" / "v.npz")
    # float32 on disk: the arrays come back to float32 precision; the scalars exactly
    for name in ("normalized", "world", "visibility", "presence"):
        np.testing.assert_array_equal(getattr(back, name), getattr(seq, name).astype(np.float32), err_msg=name)
    np.testing.assert_array_equal(back.time_s, seq.time_s)
    np.testing.assert_array_equal(back.detected, seq.detected)
    assert (back.fps, back.width, back.height, back.model, back.source) == (30.0, 640, 360, "m", "v.mp4")
    assert np.isnan(back.elapsed_s)  # the time BlazePose took is not stored


def test_npz_defaults_and_refusals(tmp_path, sequence) -> None:
    T = sequence.n_frames
    np.savez(tmp_path / "old.npz", normalized=sequence.normalized, world=sequence.world,
             visibility=sequence.visibility, time_s=sequence.time_s, fps=30.0, width=64, height=48)  # fmt: skip
    old = io.LandmarkSequence.load_npz(tmp_path / "old.npz")
    assert old.presence is not None and old.presence.shape == (T, 33) and np.isnan(old.presence).all()
    assert (old.model, old.source) == ("", str(tmp_path / "old.npz"))
    np.savez(tmp_path / "bad.npz", world=sequence.world, time_s=sequence.time_s)
    with pytest.raises(ValueError, match=r"is not a landmark file: missing keys \['fps', 'height', 'normalized'"):
        io.LandmarkSequence.load_npz(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError, match="landmark file not found"):
        io.LandmarkSequence.load_npz(tmp_path / "none.npz")
    no_size = dataclasses.replace(sequence, width=None)
    with pytest.raises(ValueError, match="needs the frame rate and the image size"):
        no_size.save_npz(tmp_path / "no_size.npz")


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_person_column_round_trips_and_is_ignored_by_the_reader(tmp_path, sequence, suffix):
    """write_landmarks(person=...) adds a nullable integer 'person' column (one id per frame, empty where nobody is
    seen); pandas reads it back as written and read_landmarks gives the same sequence as without it."""
    import pandas as pd

    ids = np.where(np.arange(T) < T // 2, 0.0, 1.0)
    ids[GAP] = np.nan
    with_person = io.write_landmarks(tmp_path / f"a{suffix}", sequence, person=ids)
    without = io.write_landmarks(tmp_path / f"b{suffix}", sequence)
    df = pd.read_csv(with_person) if suffix == ".csv" else pd.read_parquet(with_person)
    assert list(df.columns) == [*io.LANDMARK_COLUMNS, io.PERSON_COLUMN]
    per_frame = df.groupby("frame")[io.PERSON_COLUMN].first()
    np.testing.assert_array_equal(per_frame.to_numpy(dtype=float), ids)
    a, b = io.read_landmarks(with_person), io.read_landmarks(without)
    np.testing.assert_array_equal(a.normalized, b.normalized)
    np.testing.assert_array_equal(a.world, b.world)


def test_person_column_with_a_non_id_is_rejected(tmp_path, sequence):
    import pandas as pd

    path = io.write_landmarks(tmp_path / "a.csv", sequence, person=np.zeros(T))
    df = pd.read_csv(path)
    df[io.PERSON_COLUMN] = df[io.PERSON_COLUMN].astype(object)
    df.loc[0, io.PERSON_COLUMN] = "anna"
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match="column 'person' must hold person ids"):
        io.read_landmarks(path)


def test_person_ids_are_not_written_to_json(tmp_path, sequence):
    with pytest.raises(ValueError, match="not in JSON"):
        io.write_landmarks(tmp_path / "a.json", sequence, person=np.zeros(T))


# ------------------------------------------------------------------------------------------------ hostile tables
# (issue 22: a 690 kB CSV of 100,000 column names held a service worker for ~5 minutes; the reply echoed them all)


def _wide_header(n: int) -> str:
    return ",".join(f"c{i}" for i in range(n))


@pytest.mark.parametrize("n_columns", [100, 100_000])
def test_a_csv_with_too_many_columns_is_refused_before_pandas_parses_it(tmp_path, monkeypatch, n_columns) -> None:
    import pandas as pd

    p = tmp_path / "wide.csv"
    p.write_text(_wide_header(n_columns) + "\n" + ",".join("1" * n_columns) + "\n")

    def parse(*args, **kwargs):
        raise AssertionError("pandas was asked to parse the table")

    monkeypatch.setattr(pd, "read_csv", parse)
    with pytest.raises(ValueError, match="a landmark table") as err:
        io.read_landmarks(p, max_frames=100)
    assert len(str(err.value)) < 400


def test_a_parquet_with_too_many_columns_is_refused_before_it_is_read(tmp_path, monkeypatch) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = tmp_path / "wide.parquet"
    pq.write_table(pa.table({f"c{i}": [1.0] for i in range(100)}), p)

    def read(*args, **kwargs):
        raise AssertionError("the table was read")

    monkeypatch.setattr(pq, "read_table", read)
    with pytest.raises(ValueError, match="100 columns, more than the 64 a landmark table may have"):
        io.read_landmarks(p, max_frames=100)


def test_a_wrong_columns_message_names_at_most_five_columns(tmp_path, table) -> None:
    """Before: every unexpected column was listed (a 26 kB reply to a 17 kB upload of 3,000 columns)."""
    extra = {f"unexpected_column_with_a_long_name_{i:02d}_" + "x" * 30: 0.0 for i in range(50)}
    p = tmp_path / "extra.csv"
    table.assign(**extra).to_csv(p, index=False)
    with pytest.raises(ValueError, match=r"unexpected \[.*\] and 45 more\)") as err:
        io.read_landmarks(p)
    assert len(str(err.value)) < 600 and "\n" not in str(err.value)


def test_a_long_cell_is_cut_in_the_message(tmp_path, table) -> None:
    p = tmp_path / "cell.csv"
    bad = table.astype({"x": object})
    bad.loc[3, "x"] = "y" * 10_000
    bad.to_csv(p, index=False)
    with pytest.raises(ValueError, match="column 'x' must be numeric") as err:
        io.read_landmarks(p)
    assert len(str(err.value)) < 300


def _io_imports() -> dict[str, set[str]]:
    """Each module of physiopose.io → the physiopose.io modules it imports (at any depth of its code) and the
    underscore names it imports from them."""
    import ast

    folder = Path(io.__file__).parent
    graph: dict[str, set[str]] = {}
    for path in sorted(folder.glob("*.py")):
        if path.stem == "__init__":
            continue
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("physiopose.io."):
                target = node.module.removeprefix("physiopose.io.")
                deps.add(target)
                deps |= {f"{target}:{a.name}" for a in node.names if a.name.startswith("_")}
        graph[path.stem] = deps
    return graph


def test_io_modules_import_each_other_without_a_cycle_or_private_names() -> None:
    """Before: landmark_json → sequence → tables → landmark_json, and the helpers of _common imported by their
    underscore names."""
    graph = _io_imports()
    private = sorted(f"{m} imports {d}" for m, deps in graph.items() for d in deps if ":" in d)
    assert private == []
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, " → ".join((*path, module))
        if module in done:
            return
        for dep in graph.get(module, set()):
            visit(dep, (*path, module))
        done.add(module)

    for module in graph:
        visit(module, ())
    assert {"sequence", "long_table", "tables", "landmark_json"} <= done
