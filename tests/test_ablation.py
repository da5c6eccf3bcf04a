"""``keyservo ablation`` end to end on a short sequence with the committed models."""

import json

import pytest

from keyservo.evaluate import ablation
from keyservo.evaluate.score import summarize


@pytest.fixture(scope="module")
def short_ablation(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    s = ablation.AblationSettings(profile="panda-3j5kp", sequences=1, frames=12, occluder="large", out=str(out),
                                  quiet=True)
    return out, ablation.run_ablation(s)


def test_every_pipeline_is_scored_both_ways(short_ablation):
    out, r = short_ablation
    assert set(r["pipelines"]) == set(ablation.PIPELINES)
    assert r["hidden_pct"] > 0, "the large occluders hide no keypoint: the ablation measures nothing"
    for name, by_ref in r["pipelines"].items():
        for ref in ("clean", "truth"):
            assert set(ablation.METRICS) <= set(by_ref[ref]), (name, ref)
    visible = r["pipelines"]["visible-only"]["truth"]
    assert visible["detection_pct"] < 100.0, "hidden keypoints were all detected through the occluders"
    assert json.loads((out / "ablation.json").read_text())["pipelines"] == r["pipelines"]
    table = ablation.format_table(r)
    assert all(f"| {name} | clean |" in table for name in ablation.PIPELINES)


def test_inpainting_beats_visible_only_on_the_occluded_sequence(short_ablation):
    """The large occluders hide ~40 % of the keypoints from the clean detector; the inpainter must give most
    of them back (an inpainter that returned the frame unchanged would score exactly as visible-only)."""
    _, r = short_ablation
    for ref in ("clean", "truth"):
        visible, inpaint = r["pipelines"]["visible-only"][ref], r["pipelines"]["inpaint"][ref]
        assert visible["failure_pct"] >= 30.0, (ref, visible)  # the occluders do hurt the clean detector
        assert inpaint["failure_pct"] <= 0.5 * visible["failure_pct"], (ref, visible, inpaint)
        assert inpaint["detection_pct"] >= visible["detection_pct"] + 25.0, (ref, visible, inpaint)
        assert inpaint["within5_pct"] >= visible["within5_pct"] + 15.0, (ref, visible, inpaint)


def test_the_recorded_pipelines_rescore_with_keyservo_score(short_ablation):
    out, r = short_ablation
    seq = out / "seq0"
    assert {p.name for p in seq.glob("*.mcap")} >= {"occluded.mcap", "clean.mcap", "reference.mcap", "ukf.mcap"}
    for name in ("visible-only", "ukf", "inpaint+ukf"):
        mcap = seq / f"{name}.mcap"
        by_clean = summarize(mcap, reference=seq / "reference.mcap")["keypoints"]
        for k in ablation.METRICS:
            assert by_clean[k] == pytest.approx(r["pipelines"][name]["clean"][k], abs=1e-3), (name, k)


def test_bad_settings_get_one_clear_line(capsys):
    with pytest.raises(SystemExit) as exc:
        ablation.main(["--sequences", "0"])
    assert exc.value.code == 2
    assert "--sequences must be in 1..1000" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ablation.main(["--occluder", "huge"])
    assert "choose one of mixed, small, large, moving" in capsys.readouterr().err
