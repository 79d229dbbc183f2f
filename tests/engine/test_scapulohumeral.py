import runpy

import numpy as np
import pytest

from physiopose.engine.scapulohumeral import RHYTHM_COEFFICIENTS, rhythm_factor, torso_factors


def test_factors_are_one_at_rest():
    for segment in RHYTHM_COEFFICIENTS:
        assert rhythm_factor(segment, np.radians(10.0)) == pytest.approx(1.0, abs=0.006)


def test_raising_the_arm_narrows_the_shoulders_and_lengthens_the_trunk():
    rest, raised = np.radians(10.0), np.radians(120.0)
    assert rhythm_factor("shoulder_width", raised) < rhythm_factor("shoulder_width", rest) - 0.05
    assert rhythm_factor("lateral_trunk", raised) > rhythm_factor("lateral_trunk", rest) + 0.02
    f = torso_factors(raised, rest)
    assert f[2] > f[3]  # the raised side's lateral trunk is the longer one
    assert f[1] == pytest.approx(0.5 * (rhythm_factor("spine", raised) + rhythm_factor("spine", rest)))


def test_coefficients_are_those_the_derivation_script_prints(capsys):
    runpy.run_path("scripts/derive_rhythm.py", run_name="__main__")
    out = capsys.readouterr().out
    for segment, coeffs in RHYTHM_COEFFICIENTS.items():
        line = next(ln for ln in out.splitlines() if ln.startswith(f'"{segment}"'))
        printed = [float(v) for v in line.split("(")[1].split(")")[0].split(",")]
        assert np.allclose(printed, coeffs, atol=1e-6)


def test_unknown_segment_is_rejected():
    with pytest.raises(ValueError, match="unknown torso segment"):
        rhythm_factor("neck", 0.0)
