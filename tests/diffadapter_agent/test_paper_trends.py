"""`diffadapter-paper-trends`: the trend verdicts, and a micro study on the tiny backbone that completes, writes its
report and JSON, and resumes without redoing finished runs."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from diffadapter_agent import paper_trends as pt
from diffadapter_agent.demo import DemoConfig, resolve_backbone


@pytest.mark.parametrize("low, high, expected, logs, result", [
    (-0.05, -0.01, "<", 30, pt.REPRODUCES),
    (0.01, 0.05, "<", 30, pt.OPPOSITE),
    (-0.02, 0.01, "<", 30, pt.UNRESOLVED),
    (0.01, 0.05, ">", 30, pt.REPRODUCES),
    (-0.05, -0.01, ">", 30, pt.OPPOSITE),
    (0.0, 0.03, ">", 30, pt.UNRESOLVED),  # touching 0 is not beyond noise
    (-0.01, 0.02, "=", 30, pt.CONSISTENT),
    (0.01, 0.02, "=", 30, pt.DIFFERS),
    (-0.05, -0.04, "<", 1, pt.UNRESOLVED),  # one log: the interval is a point, no verdict
    (0.01, 0.01, "=", 1, pt.UNRESOLVED),
])
def test_verdict(low, high, expected, logs, result):
    assert pt.verdict(low, high, expected, logs) == result


@pytest.mark.parametrize("low, high, expected", [(0.1, -0.1, "<"), (float("nan"), 0.0, "<"), (-0.1, 0.1, "?")])
def test_verdict_rejects_bad_input(low, high, expected):
    with pytest.raises(ValueError):
        pt.verdict(low, high, expected, 10)


@pytest.mark.parametrize("mean, low, high, logs, result", [
    (0.06, 0.01, 0.11, 100, pt.GOAL_MET),
    (0.05, 0.001, 0.10, 100, pt.GOAL_MET),  # exactly +5 with the interval above 0
    (0.03, 0.01, 0.05, 100, pt.GOAL_SHORT),
    (0.07, -0.01, 0.15, 100, pt.GOAL_NOT_ABOVE),  # +7 on average, but within noise
    (0.07, 0.0, 0.15, 100, pt.GOAL_NOT_ABOVE),  # touching 0 is not above
    (-0.02, -0.05, 0.01, 100, pt.GOAL_NOT_ABOVE),
    (0.07, 0.07, 0.07, 1, pt.GOAL_NOT_ABOVE),  # one log: no interval
])
def test_goal_verdict(mean, low, high, logs, result):
    assert pt.goal_verdict(mean, low, high, logs) == result


def test_goal_verdict_rejects_a_mean_outside_its_interval():
    with pytest.raises(ValueError):
        pt.goal_verdict(0.2, 0.0, 0.1, 10)


def test_the_baseline_study_compares_every_diffadapter_row_to_the_mlp():
    base = pt.studies((1, 2, 3), 2, 6, ("baseline", "diffgrpo"))["baseline"]
    assert base.goal and [r.run for r in base.rows] == [pt.MLP, "final_cache", "full", "diffgrpo"]
    assert all(c.reference == pt.MLP and c.expected == ">" for c in base.comparisons)
    assert "diffgrpo" not in [r.run for r in pt.studies((1, 2, 3), 2, 6, ("baseline",))["baseline"].rows]
    runs = pt.runs_of(("baseline",), (2,), 2)
    assert list(runs) == ["full", pt.MLP, "final_cache"] and runs[pt.MLP].kind == "mlp"


def test_verdict_sentences_say_the_outcome_plainly():
    margin = {"mean": -0.05, "low": -0.08, "high": -0.02, "logs": 40, "scenes": 300}
    assert pt.verdict_sentence("A", "B", "<", margin, pt.REPRODUCES).startswith("**reproduces**: A is below B")
    assert "+2.0" in pt.verdict_sentence("A", "B", ">", {**margin, "mean": 0.02}, pt.UNRESOLVED)


def test_paper_k_table_is_read_at_the_same_share_of_depth():
    assert pt.paper_k_pdms(2 / 6) == pytest.approx(86.9)  # K = 12 of 36
    assert pt.paper_k_pdms(1 / 6) == pytest.approx((73.0 + 84.1) / 2)  # K = 6: halfway between 4 and 8
    assert pt.paper_k_pdms(4 / 6) is None  # K = 24: beyond the paper's table
    k = pt.studies((1, 2, 3, 4, 5), 2, 6)["k_sweep"]
    assert [c.run for c in k.comparisons] == ["k1", "k3", "k4", "k5"]
    assert k.comparisons[0].paper_delta == pytest.approx((73.0 + 84.1) / 2 - 86.9)
    assert {c.run: c.expected for c in k.comparisons} == {"k1": "<", "k3": "<", "k4": "<", "k5": "<"}


def test_k_sweep_directions_follow_the_paper_when_the_reference_is_not_its_best_share():
    """The demo's K = 3 of 6 is 18 of 36 in the paper's terms, past its peak: K = 2 (12 of 36) is expected above."""
    k = pt.studies((1, 2, 3, 4, 5), 3, 6)["k_sweep"]
    expected = {c.run: c.expected for c in k.comparisons}
    assert expected == {"k1": "<", "k2": ">", "k4": "<", "k5": "<"}
    deltas = {c.run: c.paper_delta for c in k.comparisons}
    assert deltas["k2"] == pytest.approx(86.9 - (82.1 + 81.1) / 2) and deltas["k4"] is None
    assert pt.paper_k_direction(5, 4, 6) == "<" and pt.paper_k_direction(4, 5, 6) == ">"  # both beyond the table


def test_the_full_budget_is_the_default_and_anything_less_is_labelled_reduced():
    assert pt.is_full_budget(pt.TrendsConfig())
    assert pt.is_full_budget(pt.TrendsConfig(out="elsewhere", report="x.md", threads=2))
    assert not pt.is_full_budget(pt.TrendsConfig(seeds=(0,)))
    assert not pt.is_full_budget(pt.TrendsConfig(demo=replace(pt.TrendsConfig().demo, train_steps=300)))


def test_bad_options_fail_with_one_line(capsys, tmp_path):
    for args, words in ((["--seeds", "0", "0"], "distinct"), (["--image-size", "big"], "--image-size"),
                        (["--backbone", "tiny", "--k-values", "4"], "K <= 3")):
        assert pt.main(["--out", str(tmp_path / "o"), "--report", str(tmp_path / "r.md"), *args]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("diffadapter-paper-trends: error:") and words in err and "\n" not in err
    assert not (tmp_path / "r.md").exists()


def _micro(tmp_path, **changes) -> pt.TrendsConfig:
    demo = DemoConfig(backbone="tiny", scenes=14, image_width=160, image_height=90, train_steps=2, batch_size=4,
                      warmup_steps=1, plots=0, progress=False)
    cfg = pt.TrendsConfig(out=str(tmp_path / "work"), report=str(tmp_path / "docs" / "trends.md"), seeds=(3,),
                          studies=("denoising", "diffgrpo"), demo=demo, rft_steps=1,
                          rft_scenes_per_step=2, rft_group_size=2)
    return replace(cfg, **changes)


def test_micro_study_writes_the_report_and_a_rerun_resumes(tmp_path, monkeypatch):
    cfg = _micro(tmp_path)
    summary = pt.run_trends(cfg)
    runs = tmp_path / "work" / "seed-3" / "runs"
    made = ["diffgrpo", "full", "steps1", "steps10"]
    assert sorted(p.name for p in runs.iterdir()) == made  # no .partial left
    report = (tmp_path / "docs" / "trends.md").read_text()
    assert "REDUCED" in report and "## Verdicts" in report and "1.92" in report and "90.3" in report
    for name in cfg.studies:
        assert (tmp_path / "docs" / f"trends-{name}.png").stat().st_size > 1000
        assert f"trends-{name}.png" in report
    saved = json.loads((tmp_path / "docs" / "trends.json").read_text())
    assert saved == json.loads(json.dumps(summary))
    one_step = saved["studies"]["denoising"]["comparisons"][0]
    assert one_step["run"] == "steps1" and one_step["verdict"] == pt.UNRESOLVED  # one navtest log: no interval
    assert one_step["margin"]["logs"] == 1 and one_step["margin"]["scenes"] == 7

    # a run killed in the middle: its folder is back to .partial without a result; a rerun redoes only it
    shutil.move(runs / "steps10", runs / "steps10.partial")
    (runs / "steps10.partial" / "result.json").unlink()
    calls = []
    monkeypatch.setattr(pt, "train_agent_stage", lambda *a, **k: calls.append("train"))
    monkeypatch.setattr(pt, "_rft", lambda *a, **k: calls.append("rft"))
    evaluate = pt._evaluate
    monkeypatch.setattr(pt, "_evaluate", lambda *a, **k: calls.append("eval") or evaluate(*a, **k))
    again = pt.run_trends(cfg)
    assert calls == ["eval"] and sorted(p.name for p in runs.iterdir()) == made
    assert again["studies"]["denoising"] == summary["studies"]["denoising"]

    # a finished run is never silently reused under another budget
    with pytest.raises(ValueError, match="other settings"):
        pt.run_trends(replace(cfg, demo=replace(cfg.demo, train_steps=3)))


def test_mlp_settings_ignore_the_sft_recipe_and_agent_settings_do_not(tmp_path):
    cfg = _micro(tmp_path)
    longer = replace(cfg, demo=replace(cfg.demo, train_steps=3, backbone="mini"))
    mlp, agent = pt.Run(pt.MLP, kind="mlp"), pt.Run("full")
    assert pt.run_settings(cfg, mlp, 3) == pt.run_settings(longer, mlp, 3)  # a finished MLP stays reusable
    assert pt.run_settings(cfg, agent, 3) != pt.run_settings(longer, agent, 3)
    bigger = replace(cfg, demo=replace(cfg.demo, scenes=20))
    assert pt.run_settings(cfg, mlp, 3) != pt.run_settings(bigger, mlp, 3)  # another world: train it again
    assert pt.run_settings(cfg, mlp, 3) != pt.run_settings(cfg, mlp, 4)


def test_agent_settings_name_the_backbone_weights_not_only_its_name(tmp_path):
    """A study over another pretrained VLM (a retrained `mini`, say) never reuses runs made over the shipped one."""
    cfg = _micro(tmp_path)
    shipped = replace(cfg, demo=replace(cfg.demo, backbone="mini"))
    copy = tmp_path / "retrained"
    shutil.copytree(resolve_backbone("mini"), copy)
    same = replace(cfg, demo=replace(cfg.demo, backbone=str(copy)))
    agent = pt.Run("full")
    sha = pt.run_settings(shipped, agent, 3)["backbone_sha256"]
    assert sha == (Path(pt.__file__).parent / "pretrain" / "mini_vlm.sha256").read_text().split()[0]
    assert pt.run_settings(same, agent, 3)["backbone_sha256"] == sha  # the same files, wherever they are
    config = json.loads((copy / "config.json").read_text())
    config["text_config"]["rms_norm_eps"] = 2e-6
    (copy / "config.json").write_text(json.dumps(config))
    pt.backbone_checksum.cache_clear()
    assert pt.run_settings(same, agent, 3)["backbone_sha256"] != sha


def test_micro_baseline_study_trains_the_mlp_and_judges_the_goal(tmp_path):
    cfg = _micro(tmp_path, studies=("baseline",))
    summary = pt.run_trends(cfg)
    runs = tmp_path / "work" / "seed-3" / "runs"
    assert sorted(p.name for p in runs.iterdir()) == ["ego_status_mlp", "final_cache", "full"]
    mlp = json.loads((runs / "ego_status_mlp" / "result.json").read_text())
    assert mlp["settings"]["mlp"] == {"epochs": cfg.demo.mlp_epochs, "lr": cfg.demo.mlp_lr}
    assert (runs / "ego_status_mlp" / mlp["checkpoint"] / "model.safetensors").is_file()
    assert (runs / "ego_status_mlp" / "eval" / "scores.csv").is_file()
    study = summary["studies"]["baseline"]
    assert study["goal"] and [c["run"] for c in study["comparisons"]] == ["final_cache", "full"]
    assert {c["verdict"] for c in study["comparisons"]} == {pt.GOAL_NOT_ABOVE}  # one navtest log: no interval
    report = (tmp_path / "docs" / "trends.md").read_text()
    assert "Against the ego-status MLP" in report and "**not above**" in report
    assert "The paper's trends, in all" not in report  # the goal is not counted as a paper trend


def test_the_diffgrpo_run_is_a_diffadapter_rft_command(tmp_path):
    # the study's run is built from the documented diffadapter-rft flags; they must give scripts/rft_experiment.py's
    # settings (the runs in docs/mini-vlm.md and docs/paper-trends.md were made with exactly this config)
    from diffadapter_agent.model.diffusion.samplers import StochasticSamplerConfig
    from diffadapter_agent.training.rft.config import RFTConfig
    from diffadapter_agent.training.rft.grpo import GRPOConfig
    from diffadapter_agent.training.rft.losses import AnchorConfig
    from diffadapter_agent.training.rft.rewards import RewardConfig
    from diffadapter_agent.training.rft.run import RunConfig

    sft, data, exp, out = tmp_path / "sft", tmp_path / "data", tmp_path / "exp", tmp_path / "rft"
    for cfg, seed in ((pt.TrendsConfig(), 4), (pt.TrendsConfig(rft_steps=3, rft_lr=3e-4, rft_group_size=4), 0)):
        expected = RunConfig(
            sft_checkpoint=str(sft), split="navtrain", out=str(out), data_root=str(data), exp_root=str(exp),
            progress=cfg.demo.progress,
            rft=RFTConfig(epochs=cfg.rft_epochs, max_steps=cfg.rft_steps, scenes_per_step=cfg.rft_scenes_per_step,
                          lr=cfg.rft_lr, min_lr=cfg.rft_min_lr, seed=seed, condition_cache_scenes=100_000,
                          sampler=StochasticSamplerConfig(method="ddim", eta=1.0, min_std=0.04),
                          grpo=GRPOConfig(group_size=cfg.rft_group_size),
                          anchors=AnchorConfig(bc_weight=0.1, ref_weight=0.05)),
            reward=RewardConfig(progress_weight=5.0, ttc_weight=5.0, comfort_weight=2.0))
        assert cfg.rft.run_config(seed, sft, data, exp, out, cfg.demo.progress) == expected


DOCS = Path(__file__).resolve().parents[2] / "docs"


def _config_of(saved: dict) -> pt.TrendsConfig:
    """The TrendsConfig a saved summary was made with (JSON lists back to tuples)."""
    fields = dict(saved)
    for name in ("seeds", "studies", "k_values"):
        fields[name] = tuple(fields[name])
    return pt.TrendsConfig(**{**fields, "demo": DemoConfig(**fields["demo"])})


def test_the_committed_report_is_the_full_study_on_the_shipped_mini_vlm():
    # docs/paper-trends.md must be what the code renders from docs/paper-trends.json, made at the full budget over
    # the mini-VLM shipped now: a retrained mini-VLM (another checksum) or a hand edit fails here until the
    # study is rerun (docs/mini-vlm.md, "The paper's trends")
    saved = json.loads((DOCS / "paper-trends.json").read_text())
    cfg = _config_of(saved["config"])
    assert cfg.demo.backbone == "mini" and pt.is_full_budget(cfg)
    assert saved["backbone_sha256"] == pt.backbone_checksum("mini")
    assert pt.render_report(cfg, saved, "paper-trends") == (DOCS / "paper-trends.md").read_text()
    for name in cfg.studies:
        assert (DOCS / f"paper-trends-{name}.png").stat().st_size > 1000
