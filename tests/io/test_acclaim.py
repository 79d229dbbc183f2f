"""physiopose.io.acclaim: ASF/AMC forward kinematics against positions derived by hand, and malformed files."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.skeleton import LANDMARK_NAMES
from physiopose.evaluation.references import load_reference
from physiopose.io.acclaim import INCH_M, read_amc, read_asf, read_asf_amc

ASF = """# a root and a two-bone chain
:version 1.10
:name test
:units
  mass 1.0
  length {length}
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name upper
     direction 0 -1 0
     length 2
     axis 0 0 0  XYZ
    dof rx ry rz
    limits (-180.0 180.0)
           (-180.0 180.0)
           (-180.0 180.0)
  end
  begin
     id 2
     name lower
     direction 0 0 1
     length 1
     axis 0 0 90  XYZ
    dof rx
    limits (-10.0 170.0)
  end
:hierarchy
  begin
    root upper
    upper lower
  end
"""

AMC = """:FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 0 0 0
upper 0 0 0
lower 0
2
root 1 2 3 0 0 0
upper 0 0 90
lower 90
"""


@pytest.fixture()
def chain(tmp_path):
    asf, amc = tmp_path / "07.asf", tmp_path / "07_01.amc"
    asf.write_text(ASF.format(length=1.0))
    amc.write_text(AMC)
    return asf, amc


def test_rest_pose_is_the_bones_directions_times_their_lengths(chain):
    pts, names = read_asf_amc(*chain)
    at = {n: pts[0, i] / INCH_M for i, n in enumerate(names)}
    np.testing.assert_allclose(at["root"], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(at["upper"], [1, 0, 3], atol=1e-12)  # 2 units down
    # lower: its axis turns its frame by 90° about z, but with its angle 0 its direction (0 0 1) is kept
    np.testing.assert_allclose(at["lower"], [1, 0, 4], atol=1e-12)


def test_rotations_compose_through_the_bones_axes(chain):
    pts, names = read_asf_amc(*chain)
    at = {n: pts[1, i] / INCH_M for i, n in enumerate(names)}
    # upper: rz 90 turns (0, -2, 0) into (2, 0, 0)
    np.testing.assert_allclose(at["upper"], [3, 2, 3], atol=1e-12)
    # lower: C·Rx(90)·C⁻¹ with C = Rz(90) is a 90° turn about C·x = y: (0 0 1) → (1 0 0); then upper's Rz(90): (0 1 0)
    np.testing.assert_allclose(at["lower"], [3, 3, 3], atol=1e-12)


def test_the_length_unit_scales_bones_and_translations(tmp_path):
    asf, amc = tmp_path / "07.asf", tmp_path / "07_01.amc"
    asf.write_text(ASF.format(length=0.45))  # CMU: 0.45 units per inch
    amc.write_text(AMC)
    pts, names = read_asf_amc(asf, amc)
    np.testing.assert_allclose(pts[0, names.index("upper")], np.array([1, 0, 3]) * INCH_M / 0.45, atol=1e-12)


def test_an_amc_line_with_the_wrong_number_of_values_is_refused(chain):
    asf, amc = chain
    amc.write_text(AMC.replace("lower 90", "lower 90 5"))
    with pytest.raises(ValueError, match="'lower' has 2 values per frame, its ASF 1"):
        read_amc(amc, read_asf(asf))


def test_a_bone_missing_from_a_frame_is_refused(chain):
    asf, amc = chain
    amc.write_text(AMC.replace("upper 0 0 90\n", ""))
    with pytest.raises(ValueError, match="'upper' has 1 values lines for 2 frames"):
        read_amc(amc, read_asf(asf))


def test_a_file_that_is_not_an_asf_is_refused(tmp_path):
    bad = tmp_path / "x.asf"
    bad.write_text("HIERARCHY\nROOT Hips\n")
    with pytest.raises(ValueError, match="no :root section"):
        read_asf(bad)


def test_the_hierarchy_may_not_name_undefined_bones(chain):
    asf, _ = chain
    asf.write_text(asf.read_text().replace("upper lower", "upper lower hand"))
    with pytest.raises(ValueError, match="bone 'hand'"):
        read_asf(asf)


def test_an_amc_file_is_read_with_its_subjects_asf(tmp_path):
    (tmp_path / "07.asf").write_text(ASF.format(length=1.0))
    (tmp_path / "07_01.amc").write_text(AMC)
    ref = load_reference(tmp_path / "07_01.amc", {"left_knee": "upper"})
    assert ref.fps == 120.0 and len(ref.time_s) == 2
    np.testing.assert_allclose(ref.joints[0, LANDMARK_NAMES.index("left_knee")], np.array([1, 0, 3]) * 0.0254)
    (tmp_path / "07.asf").rename(tmp_path / "other.asf")
    (tmp_path / "more.asf").write_text("")
    with pytest.raises(FileNotFoundError, match="no skeleton 07.asf beside it"):
        load_reference(tmp_path / "07_01.amc")
