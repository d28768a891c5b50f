"""Layer-wise adapter diagnostics (paper, Appendix "Layer-wise Dynamic Analysis", Figure layerwise_conditioning).

For adapter l at denoising step s, per sample:

    update_log_ratio[l] = log10( RMS(dZ_{l,s}) / RMS(Z^in_{l,s}) )     dZ = W_up u5, Z^in = the adapter's input Z~
    cross_rms[l]        = RMS(R^cross_{l,s})                           the cross-attention residual (bottleneck)

RMS is taken over the H trajectory tokens and the channels of one sample, in float64. A freshly initialised
adapter has dZ = 0 exactly (zero W_up), so its log-ratio is -inf. `predict_eps(..., return_diagnostics=True)`
returns one `AdapterDiagnostics` per call, i.e. per denoising step; collecting them over the steps of a sampler
and plotting the (adapter x step) heatmap is the sampler's / analysis code's job.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from diffadapter_agent.model.modules.adapter import AdapterStats


@dataclass(frozen=True)
class AdapterDiagnostics:
    update_log_ratio: torch.Tensor  # (B·N, K) float64
    cross_rms: torch.Tensor  # (B·N, K) float64

    @property
    def num_adapters(self) -> int:
        return int(self.cross_rms.shape[1])

    def mean_over_samples(self) -> "AdapterDiagnostics":
        """Average over the samples -> shapes (1, K) (log-ratio averaged in log space)."""
        return AdapterDiagnostics(self.update_log_ratio.mean(dim=0, keepdim=True),
                                  self.cross_rms.mean(dim=0, keepdim=True))


def summarize(stats: Sequence[AdapterStats]) -> AdapterDiagnostics:
    """K per-adapter `AdapterStats` with (B, N) fields -> `AdapterDiagnostics` with (B·N, K) fields."""
    if not stats:
        raise ValueError("no adapter statistics recorded (the model has no DiffAdapters)")
    update = torch.stack([s.update_rms.reshape(-1) for s in stats], dim=1)
    z_in = torch.stack([s.input_rms.reshape(-1) for s in stats], dim=1)
    cross = torch.stack([s.cross_rms.reshape(-1) for s in stats], dim=1)
    return AdapterDiagnostics(update_log_ratio=torch.log10(update / z_in).detach(), cross_rms=cross.detach())
