"""Golden regression: docs/ACCURACY.md's pose2sim-single accuracy table, recomputed from the bundled development data.

The table (MPJPE 3D / MPJPE XY / mean body-angle error / bone-length variance, BlazePose and physiopose per view,
docs/ACCURACY.md "Development views: pose2sim-single") is parsed from that page itself and recomputed from
``data/landmarks/pose2sim-single/<view>.npz`` against the bundled leave-one-out reference
``data/reference/pose2sim-single/reference.npz``, to the printed precision. An accuracy change (better or worse)
therefore fails this test until docs/ACCURACY.md says so: it must be a deliberate, reviewed change.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from physiopose.evaluation.procedures import evaluate_reference_file

ROOT = Path(__file__).resolve().parents[2]
_ROW = re.compile(r"^\| (cam0\d) \((?:tuning|held-out)\) \| ([^|]+) \| ([^|]+) \|")


def _documented_rows() -> dict[str, tuple[list[float], list[float]]]:
    text = (ROOT / "docs" / "ACCURACY.md").read_text(encoding="utf-8")
    section = text[text.index("## Development views: pose2sim-single") :]
    rows = {}
    for line in section.splitlines():
        m = _ROW.match(line)
        if m:
            rows[m[1]] = tuple([float(x) for x in cell.split("/")] for cell in (m[2], m[3]))
    return rows


ROWS = _documented_rows()


def test_the_accuracy_page_has_the_four_views():
    assert sorted(ROWS) == ["cam01", "cam02", "cam03", "cam04"]


@pytest.mark.parametrize("view", sorted(ROWS))
def test_documented_accuracy_table_is_what_the_code_gives(view, tmp_path):
    ev = evaluate_reference_file(
        ROOT / "data/reference/pose2sim-single/reference.npz",
        ROOT / f"data/landmarks/pose2sim-single/{view}.npz",
        tmp_path,
        view=view,
        report=False,
    )
    methods = ev.results["views"][view]["methods"]
    for method, expected in zip(("blazepose", "refined_reset"), ROWS[view], strict=True):
        d = methods[method]
        got = [
            round(d["mpjpe_3d_mm"]["mean"], 1),
            round(d["mpjpe_xy_mm"]["mean"], 1),
            round(d["angle_error_deg"]["mean"], 1),
            round(d["bone_length_variance_mm2"]["mean"]),
        ]
        assert got == expected, f"{view} {method}: docs/ACCURACY.md says {expected}, the code gives {got}"
