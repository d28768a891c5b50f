"""Parameter accounting: trainable count and share for any config, including the real 8B backbone.

The 8B Cosmos-Reason2 / Qwen3-VL-8B backbone is built on the ``meta`` device from its published config values
(`docs/benchmarks-model.md` and `backbone.md` list them), so the count needs no weights and no download::

    python -m diffadapter_agent.model.params                 # the paper's K sweep on the 8B config
    python -m diffadapter_agent.model.params --k 12 --vocab alpamayo

Share convention: ``trainable / (frozen backbone + trainable)``, in percent. The paper reports 3.05 % at K = 12
("comprising 3.05 % of the model parameters") and a K sweep in its appendix table (`PAPER_TRAINABLE_SHARE`).
How our count compares, and why it differs, is in `docs/benchmarks-model.md` ("Parameter accounting").
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

from diffadapter_agent.model.backbone.wrapper import QwenVLBackbone
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.vla import DiffAdapterVLA

QWEN3VL_VOCAB = 151_936  # Qwen3-VL-8B-Instruct / Cosmos-Reason2-8B embedding rows (padded)
ALPAMAYO15_VOCAB = 155_697  # Alpamayo 1.5's extended vocabulary (151,669 + 4,000 + 28)
VOCABS = {"qwen": QWEN3VL_VOCAB, "alpamayo": ALPAMAYO15_VOCAB}

# The paper's appendix table "Effect of the number of selected late VLM layers": K -> trainable share [%].
PAPER_TRAINABLE_SHARE = {4: 2.03, 8: 2.54, 12: 3.05, 16: 3.56, 20: 4.06}

# Qwen3-VL-8B-Instruct's config.json values (Cosmos-Reason2-8B has the same architecture).
COSMOS_REASON2_8B_TEXT = dict(
    hidden_size=4096, intermediate_size=12288, num_hidden_layers=36, num_attention_heads=32, num_key_value_heads=8,
    head_dim=128, hidden_act="silu", max_position_embeddings=262_144, rms_norm_eps=1e-6, attention_bias=False,
    rope_parameters={"rope_type": "default", "rope_theta": 5_000_000.0, "mrope_interleaved": True,
                     "mrope_section": [24, 20, 20]},
)
COSMOS_REASON2_8B_VISION = dict(
    depth=27, hidden_size=1152, num_heads=16, intermediate_size=4304, hidden_act="gelu_pytorch_tanh", patch_size=16,
    spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=2304, out_hidden_size=4096,
    deepstack_visual_indexes=[8, 16, 24], in_channels=3,
)


def cosmos_reason2_8b_config(vocab_size: int = QWEN3VL_VOCAB) -> Qwen3VLConfig:
    """The 8B backbone's `Qwen3VLConfig` (no weights); ``vocab_size=ALPAMAYO15_VOCAB`` for the Alpamayo VLM."""
    text = dict(COSMOS_REASON2_8B_TEXT, vocab_size=vocab_size, tie_word_embeddings=False)
    return Qwen3VLConfig(text_config=text, vision_config=dict(COSMOS_REASON2_8B_VISION), tie_word_embeddings=False)


def meta_backbone(vlm_config: Qwen3VLConfig) -> QwenVLBackbone:
    """A frozen backbone whose parameters live on the ``meta`` device (shapes only, no memory)."""
    with torch.device("meta"):
        return QwenVLBackbone(Qwen3VLForConditionalGeneration(vlm_config))


def count_parameters(module: nn.Module) -> tuple[int, int]:
    """(trainable, frozen) element counts of a module, by ``requires_grad``; works on meta tensors."""
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in module.parameters() if not p.requires_grad)
    return trainable, frozen


@dataclass(frozen=True)
class ParameterReport:
    """Parameter counts of one DiffAdapterVLA.

    Attributes:
        num_late_layers: K.
        trainable: elements in ``model.trainable_parameters()``.
        frozen: elements of the backbone.
        trainable_groups: trainable elements per module (embedding, history_encoder, adapters, readout).
        backbone_groups: frozen elements per backbone part (vision, embed_tokens, decoder layers, norm, lm_head).
        per_adapter: elements of one DiffAdapter (0 without adapters).
    """

    num_late_layers: int
    trainable: int
    frozen: int
    trainable_groups: dict[str, int] = field(default_factory=dict)
    backbone_groups: dict[str, int] = field(default_factory=dict)
    per_adapter: int = 0

    @property
    def total(self) -> int:
        return self.trainable + self.frozen

    @property
    def share_percent(self) -> float:
        """trainable / (frozen + trainable), in percent (the paper's convention, see module docstring)."""
        return 100.0 * self.trainable / self.total

    def to_markdown(self) -> str:
        lines = [f"K = {self.num_late_layers}: trainable {self.trainable:,} of {self.total:,} "
                 f"({self.share_percent:.2f} %)", "", "| module | parameters |", "|---|---|"]
        lines += [f"| {name} (trainable) | {n:,} |" for name, n in self.trainable_groups.items()]
        lines += [f"| {name} (frozen) | {n:,} |" for name, n in self.backbone_groups.items()]
        return "\n".join(lines)


def parameter_report(model: DiffAdapterVLA) -> ParameterReport:
    """Count a built model (real or meta tensors)."""
    trainable_ids = {id(p) for p in model.trainable_parameters()}
    trainable = sum(p.numel() for p in model.trainable_parameters())
    groups = {}
    for name in ("embedding", "history_encoder", "adapters", "readout"):
        module = getattr(model, name, None)
        if module is not None:
            groups[name] = sum(p.numel() for p in module.parameters())
    backbone = model.backbone
    text = backbone.text_model
    backbone_groups = {
        "vision tower": sum(p.numel() for p in backbone.vlm.model.visual.parameters()),
        "embed_tokens": text.embed_tokens.weight.numel(),
        f"decoder layers (x{len(text.layers)})": sum(p.numel() for p in text.layers.parameters()),
        "final norm": sum(p.numel() for p in text.norm.parameters()),
        "lm_head": backbone.vlm.lm_head.weight.numel(),
    }
    frozen = sum(p.numel() for p in backbone.parameters() if id(p) not in trainable_ids)
    per_adapter = sum(p.numel() for p in model.adapters[0].parameters()) if model.adapters is not None else 0
    return ParameterReport(model.config.num_late_layers, trainable, frozen, groups, backbone_groups, per_adapter)


def report_for_config(config: DiffAdapterConfig, vlm_config: Qwen3VLConfig | None = None,
                      backbone: QwenVLBackbone | None = None) -> ParameterReport:
    """Build the model for ``config`` on the meta device (8B backbone by default) and count it."""
    backbone = backbone if backbone is not None else meta_backbone(vlm_config or cosmos_reason2_8b_config())
    with torch.device("meta"):
        model = DiffAdapterVLA(backbone, config)
    return parameter_report(model)


def paper_comparison(ks: Sequence[int] = tuple(PAPER_TRAINABLE_SHARE), vocab_size: int = QWEN3VL_VOCAB,
                     config: DiffAdapterConfig | None = None,
                     backbone: QwenVLBackbone | None = None) -> list[dict]:
    """Our share next to the paper's for each K, on the 8B config built once on the meta device.

    Each row also gives the trainable count the paper's share implies for the same frozen backbone,
    ``share * frozen / (1 - share)``, and the difference to ours.
    """
    base = config or DiffAdapterConfig(dtype="bfloat16")
    backbone = backbone if backbone is not None else meta_backbone(cosmos_reason2_8b_config(vocab_size))
    rows = []
    for k in ks:
        report = report_for_config(base.replace(num_late_layers=k), backbone=backbone)
        paper = PAPER_TRAINABLE_SHARE.get(k)
        implied = None if paper is None else round(paper / 100.0 * report.frozen / (1.0 - paper / 100.0))
        rows.append(dict(k=k, trainable=report.trainable, frozen=report.frozen, share=report.share_percent,
                         paper_share=paper, paper_implied_trainable=implied,
                         difference=None if implied is None else implied - report.trainable,
                         per_adapter=report.per_adapter))
    return rows


def comparison_markdown(rows: Sequence[dict]) -> str:
    lines = ["| K | trainable (ours) | share (ours) | share (paper) | trainable implied by paper | paper − ours |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        paper = "—" if r["paper_share"] is None else f"{r['paper_share']:.2f} %"
        implied = "—" if r["paper_implied_trainable"] is None else f"{r['paper_implied_trainable'] / 1e6:.1f} M"
        diff = "—" if r["difference"] is None else f"{r['difference'] / 1e6:+.1f} M"
        lines.append(f"| {r['k']} | {r['trainable'] / 1e6:.1f} M | {r['share']:.2f} % | {paper} | {implied} | {diff} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print trainable-parameter counts on the 8B config (meta device, no weights, no download).

    Examples:
        python -m diffadapter_agent.model.params
        python -m diffadapter_agent.model.params --k 12 --vocab alpamayo
    """
    parser = argparse.ArgumentParser(prog="python -m diffadapter_agent.model.params", description=main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--k", type=int, nargs="+", default=list(PAPER_TRAINABLE_SHARE),
                        help="late-layer counts K (default: the paper's sweep)")
    parser.add_argument("--vocab", choices=sorted(VOCABS), default="qwen",
                        help="embedding rows: qwen (151,936) or alpamayo (155,697)")
    parser.add_argument("--history-mlp-ratio", type=float, default=DiffAdapterConfig.history_mlp_ratio,
                        help="hidden width of the history encoder MLPs, x D (default %(default)s)")
    args = parser.parse_args(argv)
    try:
        base = DiffAdapterConfig(dtype="bfloat16", history_mlp_ratio=args.history_mlp_ratio)
        backbone = meta_backbone(cosmos_reason2_8b_config(VOCABS[args.vocab]))
        rows = paper_comparison(args.k, config=base, backbone=backbone)
        detail = report_for_config(base.replace(num_late_layers=args.k[-1]), backbone=backbone)
    except ValueError as exc:
        print(f"params: error: {exc}", file=sys.stderr)
        return 2
    print(comparison_markdown(rows))
    print()
    print(detail.to_markdown())
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
