"""Parameter accounting on the real 8B config (meta device, no weights) and on the tiny backbone."""

import pytest

from diffadapter_agent.model.backbone.tiny import build_tiny_backbone
from diffadapter_agent.model.backbone.wrapper import QwenVLBackbone
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.vla import DiffAdapterVLA
from diffadapter_agent.model.params import (
    PAPER_TRAINABLE_SHARE,
    comparison_markdown,
    cosmos_reason2_8b_config,
    count_parameters,
    main,
    meta_backbone,
    parameter_report,
    report_for_config,
)


@pytest.fixture(scope="module")
def backbone_8b() -> QwenVLBackbone:
    return meta_backbone(cosmos_reason2_8b_config())


def test_8b_backbone_is_shapes_only_with_the_published_size(backbone_8b):
    assert all(p.device.type == "meta" for p in backbone_8b.parameters())
    trainable, frozen = count_parameters(backbone_8b)
    assert trainable == 0
    assert frozen == 8_767_123_696  # Qwen3-VL-8B-Instruct's parameter count


def test_8b_share_at_k12_near_the_paper(backbone_8b):
    report = report_for_config(DiffAdapterConfig(num_late_layers=12, dtype="bfloat16"), backbone=backbone_8b)
    assert report.frozen == 8_767_123_696
    assert sum(report.trainable_groups.values()) == report.trainable
    assert 2.3 < report.share_percent < 3.3  # paper: 3.05 %; the gap is explained in docs/benchmarks-model.md
    # The K-dependent part (one adapter) matches the slope of the paper's K sweep: 0.51 % per 4 layers.
    implied = {k: s / 100 * report.frozen / (1 - s / 100) for k, s in PAPER_TRAINABLE_SHARE.items()}
    slope = (implied[20] - implied[4]) / 16
    assert report.per_adapter == pytest.approx(slope, rel=0.02)


def test_wider_history_mlps_reproduce_the_paper_sweep(backbone_8b):
    base = DiffAdapterConfig(dtype="bfloat16", history_mlp_ratio=1.75)
    for k in (4, 12, 20):
        paper = PAPER_TRAINABLE_SHARE[k]
        report = report_for_config(base.replace(num_late_layers=k), backbone=backbone_8b)
        assert report.share_percent == pytest.approx(paper, abs=0.015)


def test_tiny_report_counts_exactly_the_trainable_parameters():
    vlm, processor = build_tiny_backbone()
    model = DiffAdapterVLA(QwenVLBackbone(vlm, processor), DiffAdapterConfig.tiny())
    report = parameter_report(model)
    trainable, frozen = count_parameters(model)
    assert report.trainable == trainable == model.num_trainable_parameters()
    assert report.frozen == frozen == sum(p.numel() for p in vlm.parameters())
    assert report.per_adapter * 2 == report.trainable_groups["adapters"]
    assert "K = 2" in report.to_markdown()


def test_cli_prints_the_comparison(capsys):
    assert main(["--k", "12"]) == 0
    out = capsys.readouterr().out
    assert "| 12 |" in out and "3.05 %" in out
    assert main(["--k", "40"]) == 2  # more late layers than the backbone allows
    assert "num_late_layers" in capsys.readouterr().err


def test_markdown_handles_k_without_paper_value():
    md = comparison_markdown([dict(k=6, trainable=1, frozen=10, share=9.1, paper_share=None,
                                   paper_implied_trainable=None, difference=None, per_adapter=0)])
    assert "| 6 |" in md and "—" in md


def test_ego_status_extension_leaves_the_paper_accounting_unchanged(backbone_8b):
    paper = report_for_config(DiffAdapterConfig(num_late_layers=12, dtype="bfloat16"), backbone=backbone_8b)
    explicit_off = report_for_config(DiffAdapterConfig(num_late_layers=12, dtype="bfloat16", ego_status_input=False),
                                     backbone=backbone_8b)
    on = report_for_config(DiffAdapterConfig(num_late_layers=12, dtype="bfloat16", ego_status_input=True),
                           backbone=backbone_8b)
    assert explicit_off.trainable == paper.trainable and explicit_off.trainable_groups == paper.trainable_groups
    hidden, inner = 4096, round(4096 * 1.75)
    assert on.trainable - paper.trainable == 8 * inner + inner + inner * hidden + hidden
