"""Pose normalisation: an affine map of each coordinate from the training data's range to [-1, 1].

The paper: "Future poses are normalized using the training-data pose range and clipped during sampling." The
statistics are data, not constants: :func:`fit_pose_normalizer` computes them from the training split's future
poses, :meth:`PoseNormalizer.save` writes them as JSON next to the checkpoint, and :meth:`PoseNormalizer.load`
reads them back. ``normalize`` and ``unnormalize`` are exact inverses (up to floating point) and accept numpy
arrays or torch tensors of shape (..., H, d) (or (..., d) with per-coordinate bounds).

Choices (the paper is silent):

* Per coordinate (x, y, heading) by default, shared by all 8 future poses, as ReCogDrive does; ``per_pose=True``
  gives one range per (pose, coordinate), which uses the [-1, 1] box better for the near poses.
* ``method="minmax"`` by default (the paper's "range"); ``method="percentile"`` with ``percentile=q`` uses the
  [q, 100 - q] percentiles, which resists outliers; poses beyond them are clipped at sampling time.
* ``margin`` widens the range by a fraction of its width on both sides (default 0), so the box can leave room for
  slightly out-of-range plans; ``min_range`` guards against a degenerate (constant) coordinate.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

NORMALIZER_FILENAME = "pose_normalization.json"
NORMALIZER_FORMAT = "diffadapter-pose-normalization/v1"
FIT_METHODS = ("minmax", "percentile")
COORDINATE_NAMES = ("x", "y", "heading")  # units: m, m, rad (NAVSIM ego frame)

ArrayLike = TypeVar("ArrayLike", np.ndarray, torch.Tensor)


@dataclass(frozen=True)
class PoseNormalizer:
    """Affine per-coordinate map ``n = 2 (x - low) / (high - low) - 1``.

    Attributes:
        low: lower bound per coordinate, shape (d,) or (H, d) (``per_pose``); units of the poses (m, m, rad).
        high: upper bound, same shape; ``high > low`` element-wise.
        clip: clip normalised values to [-clip, clip] in ``normalize(..., clip=True)`` / ``unnormalize``.
        method, percentile, margin: how the bounds were fitted (recorded for the JSON file; informational).
    """

    low: tuple
    high: tuple
    clip: float = 1.0
    method: str = "minmax"
    percentile: float = 0.0
    margin: float = 0.0

    def __post_init__(self) -> None:
        low, high = np.asarray(self.low, dtype=np.float64), np.asarray(self.high, dtype=np.float64)
        if low.shape != high.shape or low.ndim not in (1, 2):
            raise ValueError(f"low {low.shape} and high {high.shape} must share a shape (d,) or (H, d)")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError("normalisation bounds must be finite")
        if np.any(high <= low):
            bad = np.argwhere(high <= low)[0].tolist()
            raise ValueError(f"normalisation bound high <= low at index {bad}: low={low.tolist()}, high={high.tolist()}")
        if self.clip <= 0:
            raise ValueError(f"clip must be positive, got {self.clip}")

    # ------------------------------------------------------------------------------------------- arrays
    @property
    def low_array(self) -> np.ndarray:
        return np.asarray(self.low, dtype=np.float64)

    @property
    def high_array(self) -> np.ndarray:
        return np.asarray(self.high, dtype=np.float64)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.low_array.shape

    def _bounds_like(self, x: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        if tuple(x.shape[-len(self.shape):]) != self.shape:
            raise ValueError(f"poses of shape {tuple(x.shape)} do not end in the normaliser's shape {self.shape}")
        lo, hi = self.low_array, self.high_array
        if isinstance(x, torch.Tensor):
            return (torch.as_tensor(lo, dtype=x.dtype, device=x.device),
                    torch.as_tensor(hi, dtype=x.dtype, device=x.device))
        return lo.astype(x.dtype, copy=False), hi.astype(x.dtype, copy=False)

    # ----------------------------------------------------------------------------------------- the map
    def normalize(self, poses: ArrayLike, clip: bool = False) -> ArrayLike:
        """Physical poses (..., H, d) -> normalised; ``clip=True`` clips to [-clip, clip]."""
        lo, hi = self._bounds_like(poses)
        n = 2.0 * (poses - lo) / (hi - lo) - 1.0
        return _clip(n, self.clip) if clip else n

    def unnormalize(self, values: ArrayLike, clip: bool = True) -> ArrayLike:
        """Normalised values (..., H, d) -> physical poses; clips to [-clip, clip] first by default."""
        lo, hi = self._bounds_like(values)
        v = _clip(values, self.clip) if clip else values
        return lo + (v + 1.0) * 0.5 * (hi - lo)

    # ------------------------------------------------------------------------------------------ storage
    def to_dict(self) -> dict:
        return {
            "format": NORMALIZER_FORMAT,
            "coordinates": list(COORDINATE_NAMES[: self.shape[-1]]) if self.shape[-1] <= 3 else None,
            "low": self.low_array.tolist(),
            "high": self.high_array.tolist(),
            "clip": self.clip,
            "method": self.method,
            "percentile": self.percentile,
            "margin": self.margin,
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "PoseNormalizer":
        if data.get("format") != NORMALIZER_FORMAT:
            raise ValueError(f"{source}: field 'format' must be {NORMALIZER_FORMAT!r}, got {data.get('format')!r}")
        for key in ("low", "high"):
            if key not in data:
                raise ValueError(f"{source}: missing field {key!r}")
        return cls(
            low=_as_nested_tuple(data["low"]),
            high=_as_nested_tuple(data["high"]),
            clip=float(data.get("clip", 1.0)),
            method=str(data.get("method", "minmax")),
            percentile=float(data.get("percentile", 0.0)),
            margin=float(data.get("margin", 0.0)),
        )

    def save(self, path: str | Path) -> Path:
        """Write the JSON file; a directory gets :data:`NORMALIZER_FILENAME` inside it. Returns the file path."""
        path = Path(path)
        if path.is_dir():
            path = path / NORMALIZER_FILENAME
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "PoseNormalizer":
        """Read a file written by :meth:`save` (or the directory holding :data:`NORMALIZER_FILENAME`)."""
        path = Path(path)
        if path.is_dir():
            path = path / NORMALIZER_FILENAME
        if not path.is_file():
            raise ValueError(f"pose normalisation file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
        return cls.from_dict(data, source=str(path))


def fit_pose_normalizer(
    poses: np.ndarray | torch.Tensor,
    method: str = "minmax",
    percentile: float = 0.5,
    per_pose: bool = False,
    margin: float = 0.0,
    min_range: float = 1e-3,
    clip: float = 1.0,
) -> PoseNormalizer:
    """Fit the bounds from training poses.

    Args:
        poses: (N, H, d) future poses of the training split (physical units), finite.
        method: "minmax" or "percentile" (bounds at the ``percentile`` and ``100 - percentile`` percentiles).
        percentile: lower percentile in [0, 50) for ``method="percentile"``; ignored for "minmax".
        per_pose: one range per (pose, coordinate) instead of per coordinate.
        margin: widen each range by ``margin * width`` on both sides (>= 0).
        min_range: a coordinate whose range is narrower is widened symmetrically to this width.
        clip: the normaliser's clip value.
    """
    arr = poses.detach().cpu().double().numpy() if isinstance(poses, torch.Tensor) else np.asarray(poses, np.float64)
    if arr.ndim != 3 or arr.shape[0] == 0:
        raise ValueError(f"poses must have shape (N, H, d) with N >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("poses contain NaN or inf; drop invalid samples before fitting the normaliser")
    if method not in FIT_METHODS:
        raise ValueError(f"method must be one of {FIT_METHODS}, got {method!r}")
    if method == "percentile" and not 0.0 <= percentile < 50.0:
        raise ValueError(f"percentile must lie in [0, 50), got {percentile}")
    if margin < 0 or min_range <= 0:
        raise ValueError(f"margin must be >= 0 and min_range > 0, got margin={margin}, min_range={min_range}")
    flat = arr if per_pose else arr.reshape(-1, arr.shape[-1])  # (N, H, d) or (N*H, d)
    if method == "minmax":
        lo, hi = flat.min(axis=0), flat.max(axis=0)
    else:
        lo, hi = np.percentile(flat, percentile, axis=0), np.percentile(flat, 100.0 - percentile, axis=0)
    width = hi - lo
    lo, hi = lo - margin * width, hi + margin * width
    centre, width = 0.5 * (lo + hi), np.maximum(hi - lo, min_range)
    lo, hi = centre - 0.5 * width, centre + 0.5 * width
    return PoseNormalizer(
        low=_as_nested_tuple(lo.tolist()),
        high=_as_nested_tuple(hi.tolist()),
        clip=clip,
        method=method,
        percentile=percentile if method == "percentile" else 0.0,
        margin=margin,
    )


def _clip(x: ArrayLike, c: float) -> ArrayLike:
    return x.clamp(-c, c) if isinstance(x, torch.Tensor) else np.clip(x, -c, c)


def _as_nested_tuple(values) -> tuple:
    if isinstance(values, (list, tuple)):
        return tuple(_as_nested_tuple(v) for v in values)
    value = float(values)
    if not math.isfinite(value):
        raise ValueError(f"normalisation bound {value} is not finite")
    return value
