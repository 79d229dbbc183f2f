"""physiopose.prior.mocap: motion-capture files for training, and bodies of the wrong size refused."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.skeleton import JOINTS, LANDMARK_NAMES
from physiopose.prior.mocap import read_mocap_file


def _write_csv(path, joints: np.ndarray, scale: float) -> None:
    names = [LANDMARK_NAMES[int(j)] for j in JOINTS]
    header = ["time_s"] + [f"{n}_{a}" for n in names for a in "xyz"]
    rows = [[f"{t / 30:.6f}"] + [f"{v * scale:.6f}" for v in frame.ravel()] for t, frame in enumerate(joints)]
    path.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")


def test_a_csv_in_millimetres_is_read_with_its_unit(tmp_path, synthetic_mocap):
    f = tmp_path / "trial.csv"
    _write_csv(f, synthetic_mocap, 1000.0)
    seq = read_mocap_file(f, units="mm")
    np.testing.assert_allclose(seq.joints, synthetic_mocap, atol=1e-6)
    assert seq.fps == pytest.approx(30.0, rel=1e-4)  # from 6-decimal time stamps


def test_a_body_of_the_wrong_size_names_the_unit(tmp_path, synthetic_mocap):
    f = tmp_path / "trial.csv"
    _write_csv(f, synthetic_mocap, 100.0)  # centimetres read as metres: 40 m thighs
    with pytest.raises(ValueError, match=r"the thighs are 4\d\.?\d* m long .*wrong length unit \(read as 'm'\)"):
        read_mocap_file(f, units="m")
