import json

import numpy as np
import pytest
from scipy import stats as sps

from physiopose.evaluation import stats
from physiopose.evaluation.core import METHODS, SequenceInput, evaluate_sequences, score_sequence, write_results


# --- statistics ---------------------------------------------------------------------------------------------
def test_known_paired_shift_gives_a_small_p():
    rng = np.random.default_rng(0)
    a = rng.gamma(2.0, 10.0, 200)
    b = a + 3.0 + rng.normal(0, 1.0, 200)
    r = stats.paired_wilcoxon(a, b)
    assert r["p"] < 1e-20
    assert r["median_diff"] == pytest.approx(-3.0, abs=0.3)
    assert r["n"] == 200
    assert r["p"] == pytest.approx(sps.wilcoxon(a - b).pvalue)


def test_identical_inputs_give_p_one():
    a = np.array([1.0, 2.0, 3.0, 4.0])
    assert stats.paired_wilcoxon(a, a)["p"] == 1.0


def test_nan_pairs_are_dropped_and_too_few_pairs_give_nan():
    a = np.array([1.0, np.nan, 3.0, 5.0])
    b = np.array([0.0, 1.0, np.nan, 4.0])
    r = stats.paired_wilcoxon(a, b)
    assert r["n"] == 2
    assert np.isnan(stats.paired_wilcoxon([1.0], [2.0])["p"])


def test_holm_on_hand_values():
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 = 0.04 -> running max 0.06
    assert np.allclose(stats.holm(p), [0.03, 0.06, 0.06, 0.02])
    assert np.allclose(stats.holm([0.5, 0.9]), [1.0, 1.0])
    out = stats.holm([0.01, np.nan, 0.02])
    assert np.isnan(out[1]) and np.allclose(out[[0, 2]], [0.02, 0.02])
    fam = stats.significance_family({"a": {"p": 0.01}, "b": {"p": 0.04}}, alpha=0.05)
    assert fam["a"]["p_holm"] == pytest.approx(0.02) and fam["a"]["significant"]
    assert fam["b"]["p_holm"] == pytest.approx(0.04) and fam["b"]["significant"]


def test_paired_block_means_on_hand_values():
    a = np.arange(10.0)
    b = np.zeros(10)
    am, bm = stats.paired_block_means(a, b, 4)  # blocks 0-3, 4-7, 8-9 (the last one short but half full)
    assert np.allclose(am, [1.5, 5.5, 8.5]) and np.allclose(bm, 0)
    a2 = a.copy()
    a2[4:7] = np.nan  # block 2 keeps one frame of four: dropped
    b2 = b.copy()
    b2[0] = np.nan  # a NaN on one side drops the frame from both
    am, bm = stats.paired_block_means(a2, b2, 4)
    assert np.allclose(am, [2.0, 8.5]) and np.allclose(bm, [0.0, 0.0])
    am, _ = stats.paired_block_means(a2, b2, 4, min_frames=1)
    assert np.allclose(am, [2.0, 7.0, 8.5])
    with pytest.raises(ValueError, match="same length"):
        stats.paired_block_means(a, b[:5], 4)


def test_block_tests_count_blocks_not_frames(short_recording):
    rec = short_recording
    seq = SequenceInput(
        "v", "held-out", rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera, rec.true_camera
    )
    st = evaluate_sequences([seq], block_s=0.5).results["statistics"]  # 60 frames at 30 fps: 4 blocks of 15
    assert st["unit"] == "block" and st["per_angle"]["groups"]["v"]["left_knee_flexion"]["n"] == 4
    assert "block" in st["test"] and "block" in st["caveat"]


# --- scoring and the harness --------------------------------------------------------------------------------
def test_score_of_a_scaled_shifted_copy_is_zero(short_recording):
    gt = short_recording.true_world
    s = score_sequence(0.9 * gt + np.array([0.1, 0.2, 2.0]), gt)
    assert np.nanmax(s.joint_3d) < 1e-9 and np.nanmax(s.pa) < 1e-6
    assert max(np.nanmax(v) for v in s.angles.values()) < 1e-6
    assert max(abs(v) for v in s.bone_bias.values()) < 1e-6


@pytest.fixture(scope="module")
def evaluation(short_recording):
    rec = short_recording
    seqs = []
    for k, name in enumerate(("v1", "v2")):
        sl = slice(0, 40) if k == 0 else slice(20, 60)
        seqs.append(
            SequenceInput(
                name,
                "tuning" if k == 0 else "held-out",
                rec.normalized[sl],
                rec.world[sl],
                rec.visibility[sl],
                rec.fps,
                rec.camera,
                rec.true_camera[sl],
            )
        )
    return evaluate_sequences(seqs, recording="synthetic")


def test_results_have_every_method_view_and_metric(evaluation, tmp_path):
    res = evaluation.results
    assert set(res["views"]) == {"v1", "v2"}
    assert res["views"]["v1"]["split"] == "tuning" and res["views"]["v2"]["split"] == "held-out"
    for v in ("v1", "v2"):
        for m in METHODS:
            d = res["views"][v]["methods"][m]
            for key in ("mpjpe_3d_mm", "mpjpe_xy_mm", "pa_mpjpe_mm"):
                assert d[key]["mean"] > 0 and d[key]["std"] >= 0
            assert set(d["angle_error_deg"]) >= {"mean", "left_knee_flexion"}
            assert 0 <= d["share_below_12deg"] <= 1
            assert "mean" in d["bone_length_variance_mm2"]
    assert set(res["summary"]) == {"all", "tuning", "held-out"}
    # the first video has nothing to reuse; the second reuses the first's ratios
    assert res["views"]["v1"]["methods"]["refined_reset"] == res["views"]["v1"]["methods"]["refined_reused"]
    assert res["views"]["v2"]["refinement"]["reused_from_previous_video"]
    st = res["statistics"]
    assert "Holm" in st["correction"] and "Wilcoxon" in st["test"]
    assert st["unit"] == "frame" and st["per_angle"]["groups"]["v1"]["left_knee_flexion"]["n"] == 40
    for v in ("v1", "v2"):
        d = res["views"][v]["methods"]["refined_reset"]
        assert d["angle_error_p95_deg"] >= d["angle_error_deg"]["mean"]
        assert d["spikes"]["total"] == sum(d["spikes"][k] for k in d["spikes"] if k != "total")
    assert st["per_landmark"]["family_size"] == 12 * 5  # v1, v2, all, tuning, held-out
    assert st["per_angle"]["family_size"] == 8 * 5
    p = write_results(evaluation, tmp_path)
    assert json.loads(p.read_text())["schema"] == "physiopose.evaluation/1"


def test_bone_length_only_has_zero_fixed_bone_variance(evaluation):
    bv = evaluation.results["views"]["v1"]["methods"]["bone_length_only"]["bone_length_variance_mm2"]
    assert bv["left_femur"] < 1e-6 and bv["pelvis"] < 1e-6


def test_report_writes_markdown_and_figures(evaluation, tmp_path):
    pytest.importorskip("matplotlib")
    from physiopose.evaluation.report import write_report

    p = write_report(evaluation, tmp_path)
    text = p.read_text()
    for heading in (
        "## MPJPE",
        "## Body-angle errors",
        "## Bone-length consistency",
        "## Statistical significance",
        "## Ablation",
    ):
        assert heading in text
    assert "held-out" in text and "Holm" in text
    for f in (
        "fig_mpjpe.png",
        "fig_angles.png",
        "fig_angles_per_sequence.png",
        "fig_bone_variance.png",
        "fig_mpjpe_time.png",
    ):
        assert (tmp_path / f).stat().st_size > 10_000


def test_cli_reference_mode(tmp_path, short_recording):
    typer_testing = pytest.importorskip("typer.testing")
    from physiopose.cli import app
    from physiopose.io import LandmarkSequence

    rec = short_recording
    T = 40
    cap = LandmarkSequence(
        time_s=np.arange(T) / rec.fps,
        normalized=rec.normalized[:T],
        world=rec.world[:T],
        visibility=rec.visibility[:T],
        presence=np.full((T, 33), np.nan),
        fps=rec.fps,
        width=rec.camera.width,
        height=rec.camera.height,
        model="synthetic",
    )
    cap.save_npz(tmp_path / "lm.npz")
    np.savez(tmp_path / "ref.npz", joints=rec.true_world[:T], fps=rec.fps)
    r = typer_testing.CliRunner().invoke(
        app,
        [
            "evaluate",
            "--reference",
            str(tmp_path / "ref.npz"),
            "--landmarks",
            str(tmp_path / "lm.npz"),
            "--time-offset",
            "0",
            "--no-report",
            "-o",
            str(tmp_path / "out"),
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["reference"]["time_offset_s"] == 0.0
    assert set(res["views"]["lm"]["methods"]) == set(METHODS)
    r = typer_testing.CliRunner().invoke(app, ["evaluate", "-o", str(tmp_path / "x")])
    assert r.exit_code == 2
