"""Matplotlib figures: the layer-wise diagnostics heatmap and training curves.

Both functions write a PNG and return its path. They use ``matplotlib.figure.Figure`` directly (no pyplot global
state, no display backend), so they are safe in worker processes and tests.

* :func:`plot_layerwise_heatmap` is the paper's layer-wise conditioning figure: panel (a) the base-10 log of the
  adapter update RMS over the incoming trajectory-state RMS, panel (b) the RMS of the trajectory-to-condition
  cross-attention residual; rows are adapters (0 = first late layer), columns are denoising steps (noisiest
  first, labelled with their timestep).
* :func:`collect_layerwise_diagnostics` runs the deterministic sampler with a model's diagnostics switched on and
  returns the (adapters x steps) matrices the heatmap plots (averaged over the samples of the batch).
* :func:`plot_curves` draws named series against a step axis, optionally with a second y axis (e.g. the SFT loss
  and the cross-attention RMS, as in the paper's training-dynamics figure).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from diffadapter_agent.model.diffusion import NoiseSchedule, sample

Series = Sequence[float] | tuple[Sequence[float], Sequence[float]]


def _as_matrix(values, name: str) -> np.ndarray:
    arr = np.asarray(values.detach().cpu() if hasattr(values, "detach") else values, dtype=np.float64)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty (adapters, steps) matrix, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class LayerwiseDiagnostics:
    """Adapter diagnostics over one sampling run.

    Attributes:
        update_log_ratio: (A, N) mean over samples of log10(RMS(dZ) / RMS(Z_in)); -inf for an adapter that has not
            moved off its zero-update initialisation.
        cross_rms: (A, N) mean over samples of the cross-attention residual RMS.
        timesteps: the N sampler timesteps, noisiest first.
    """

    update_log_ratio: np.ndarray
    cross_rms: np.ndarray
    timesteps: tuple[int, ...]

    def plot(self, path: str | Path, title: str | None = None) -> Path:
        return plot_layerwise_heatmap(self.update_log_ratio, self.cross_rms, self.timesteps, path, title=title)


def collect_layerwise_diagnostics(model: Any, cache: Any, x_T: Any, schedule: Any = None,
                                  config: Any = None) -> tuple[Any, LayerwiseDiagnostics]:
    """Sample deterministically and record every adapter's diagnostics at every step.

    Args:
        model: anything with ``predict_eps(cache, x_s, s, return_diagnostics=True) -> (eps, diag)`` where
            ``diag.mean_over_samples()`` has (1, A) ``update_log_ratio`` and ``cross_rms`` (``DiffAdapterVLA``).
        cache: the model's condition cache for the batch.
        x_T: (B, H, d) initial noise.
        schedule: a ``NoiseSchedule`` (default: the standard one); config: a ``SamplerConfig`` (default: paper's).

    Returns:
        (the ``SampleResult``, the :class:`LayerwiseDiagnostics`).
    """
    import torch


    records = []

    def eps_fn(x, s):
        eps, diag = model.predict_eps(cache, x, s, return_diagnostics=True)
        records.append(diag.mean_over_samples())
        return eps

    with torch.no_grad():
        result = sample(eps_fn, schedule or NoiseSchedule(), x_T, config)
    ratio = np.stack([r.update_log_ratio[0].double().cpu().numpy() for r in records], axis=1)  # (A, N)
    cross = np.stack([r.cross_rms[0].double().cpu().numpy() for r in records], axis=1)
    return result, LayerwiseDiagnostics(ratio, cross, tuple(result.timesteps))


def plot_layerwise_heatmap(
    update_log_ratio,
    cross_rms,
    timesteps: Sequence[int],
    path: str | Path,
    adapter_labels: Sequence[str] | None = None,
    title: str | None = None,
    annotate: bool = True,
) -> Path:
    """Write the two-panel adapters x steps heatmap.

    Args:
        update_log_ratio: (A, N) ``log10(RMS(dZ) / RMS(Z_in))`` per adapter and denoising step.
        cross_rms: (A, N) RMS of the cross-attention residual per adapter and step.
        timesteps: the N timesteps of the steps (noisiest first), used as column labels.
        path: output PNG path (parent folders are created).
        adapter_labels: optional A row labels (default "0" .. "A-1").
        title: optional figure title.
        annotate: print each cell's value (sensible for up to ~20 x 10 cells).
    """
    ratio, cross = _as_matrix(update_log_ratio, "update_log_ratio"), _as_matrix(cross_rms, "cross_rms")
    if ratio.shape != cross.shape:
        raise ValueError(f"update_log_ratio {ratio.shape} and cross_rms {cross.shape} must have the same shape")
    n_adapters, n_steps = ratio.shape
    if len(timesteps) != n_steps:
        raise ValueError(f"{len(timesteps)} timesteps given for {n_steps} step columns")
    labels = list(adapter_labels) if adapter_labels is not None else [str(i) for i in range(n_adapters)]
    if len(labels) != n_adapters:
        raise ValueError(f"{len(labels)} adapter labels given for {n_adapters} adapter rows")

    fig = Figure(figsize=(4.0 + 1.1 * n_steps, 1.2 + 0.35 * n_adapters), constrained_layout=True)
    axes = fig.subplots(1, 2)
    panels = (
        (ratio, "(a) log10 RMS(ΔZ) / RMS(Z_in)", "viridis"),
        (cross, "(b) RMS cross-attention residual", "magma"),
    )
    for ax, (data, panel_title, cmap) in zip(axes, panels):
        finite = data[np.isfinite(data)]
        vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        shown = np.ma.masked_invalid(data)  # -inf (an adapter still at its zero-update init) is left blank
        image = ax.imshow(shown, aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1e-9)
        ax.set_xticks(range(n_steps), [f"t={t}" for t in timesteps])
        ax.set_yticks(range(n_adapters), labels)
        ax.set_xlabel("denoising step")
        ax.set_ylabel("adapter")
        ax.set_title(panel_title, fontsize=10)
        fig.colorbar(image, ax=ax, shrink=0.9)
        if annotate and n_adapters * n_steps <= 400:
            mid = 0.5 * (vmin + vmax)
            for i in range(n_adapters):
                for j in range(n_steps):
                    value = data[i, j]
                    colour = "white" if value < mid else "black"  # both colormaps are dark at the low end
                    text = f"{value:.2f}" if np.isfinite(value) else ("-inf" if value < 0 else "nan")
                    ax.text(j, i, text, ha="center", va="center", fontsize=7,
                            color=colour if np.isfinite(value) else "black")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _series_xy(series: Series) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(series, tuple) and len(series) == 2 and np.ndim(series[0]) == 1 and np.ndim(series[1]) == 1:
        x, y = np.asarray(series[0], dtype=np.float64), np.asarray(series[1], dtype=np.float64)
    else:
        y = np.asarray(series, dtype=np.float64)
        x = np.arange(len(y), dtype=np.float64)
    if x.shape != y.shape or y.ndim != 1:
        raise ValueError(f"a curve needs matching 1-D steps and values, got {x.shape} and {y.shape}")
    return x, y


def plot_curves(
    curves: Mapping[str, Series],
    path: str | Path,
    xlabel: str = "step",
    ylabel: str = "loss",
    title: str | None = None,
    logy: bool = False,
    secondary: Mapping[str, Series] | None = None,
    secondary_ylabel: str = "",
) -> Path:
    """Write named curves as one PNG.

    Args:
        curves: name -> values (plotted against 0..n-1) or ``(steps, values)``; NaN values leave gaps.
        path: output PNG path.
        xlabel, ylabel, title: axis labels and an optional title.
        logy: logarithmic primary y axis (values must be positive).
        secondary: optional curves on a second y axis (dashed), labelled ``secondary_ylabel``.
    """
    if not curves and not secondary:
        raise ValueError("plot_curves needs at least one curve")
    fig = Figure(figsize=(7.0, 4.0), constrained_layout=True)
    ax = fig.subplots()
    handles = []
    for name, series in curves.items():
        x, y = _series_xy(series)
        handles += ax.plot(x, y, label=name, linewidth=1.4)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if secondary:
        ax2 = ax.twinx()
        colours = iter(["tab:red", "tab:purple", "tab:brown", "tab:gray"])
        for name, series in secondary.items():
            x, y = _series_xy(series)
            handles += ax2.plot(x, y, "--", label=name, linewidth=1.2, color=next(colours, None))
        ax2.set_ylabel(secondary_ylabel)
    ax.legend(handles=handles, loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path
