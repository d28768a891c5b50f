"""The heatmap and curve figures are written as valid PNGs, and bad inputs are rejected."""

import numpy as np
import pytest
from PIL import Image

from diffadapter_agent.analysis.plots import plot_curves, plot_layerwise_heatmap


def test_heatmap_png_written(tmp_path):
    rng = np.random.default_rng(0)
    ratio = np.log10(rng.uniform(0.1, 0.8, size=(12, 5)))
    cross = rng.uniform(0.15, 0.78, size=(12, 5))
    path = plot_layerwise_heatmap(ratio, cross, [80, 60, 40, 20, 0], tmp_path / "fig" / "heatmap.png", title="tiny")
    assert path.is_file() and path.stat().st_size > 5_000
    with Image.open(path) as img:
        assert img.format == "PNG" and img.size[0] > img.size[1] > 100


def test_heatmap_rejects_mismatched_shapes(tmp_path):
    with pytest.raises(ValueError, match="same shape"):
        plot_layerwise_heatmap(np.zeros((3, 5)), np.zeros((3, 4)), range(5), tmp_path / "x.png")
    with pytest.raises(ValueError, match="timesteps"):
        plot_layerwise_heatmap(np.zeros((3, 5)), np.zeros((3, 5)), [1, 2], tmp_path / "x.png")
    with pytest.raises(ValueError, match="matrix"):
        plot_layerwise_heatmap(np.zeros(5), np.zeros(5), range(5), tmp_path / "x.png")


def test_curves_png_with_secondary_axis(tmp_path):
    loss = np.exp(-np.linspace(0, 3, 50)) + 0.05
    path = plot_curves(
        {"train": loss, "val": (np.arange(0, 50, 10), loss[::10] * 1.1)},
        tmp_path / "loss.png",
        logy=True,
        secondary={"cross RMS": np.linspace(0.28, 0.37, 50)},
        secondary_ylabel="RMS",
    )
    with Image.open(path) as img:
        assert img.format == "PNG"
    with pytest.raises(ValueError, match="at least one"):
        plot_curves({}, tmp_path / "empty.png")


def test_collect_diagnostics_from_the_tiny_model(tmp_path):
    import torch

    from diffadapter_agent.model.backbone import QwenVLBackbone, build_features
    from diffadapter_agent.model.backbone.tiny import build_tiny_backbone, random_planning_samples
    from diffadapter_agent.model.config import DiffAdapterConfig
    from diffadapter_agent.model.diffusion import NoiseSchedule, SamplerConfig, sample
    from diffadapter_agent.model.vla import DiffAdapterVLA
    from diffadapter_agent.analysis.plots import collect_layerwise_diagnostics

    vlm, processor = build_tiny_backbone()
    backbone = QwenVLBackbone(vlm, processor)
    model = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny()).eval()
    with torch.no_grad():
        for p in model.trainable_parameters():  # leave the zero-update init so every cell is finite
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
        cache = model.encode_condition(build_features(random_planning_samples(2), processor, backbone))
    x_T = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(0))
    cfg = SamplerConfig(num_steps=3)
    result, diag = collect_layerwise_diagnostics(model, cache, x_T, NoiseSchedule(), cfg)
    assert diag.update_log_ratio.shape == diag.cross_rms.shape == (2, 3)
    assert diag.timesteps == (66, 33, 0) and np.all(np.isfinite(diag.update_log_ratio))
    with torch.no_grad():
        plain = sample(lambda x, s: model.predict_eps(cache, x, s), NoiseSchedule(), x_T, cfg)
    assert torch.equal(result.trajectory, plain.trajectory)  # diagnostics do not change the computation
    assert diag.plot(tmp_path / "diag.png").is_file()


def test_heatmap_tolerates_minus_inf(tmp_path):
    ratio = np.full((2, 3), -np.inf)
    path = plot_layerwise_heatmap(ratio, np.zeros((2, 3)), [2, 1, 0], tmp_path / "inf.png")
    assert path.is_file()
