"""Per-dimension affine normalisation (Diffusion Policy's "limits" mode), stored with a policy.

``normalize(x) = x * scale + offset`` maps each fitted dimension's range ``[min, max]`` onto
``[-1, 1]``; ``unnormalize`` inverts it. Both are plain tensor arithmetic, so gradients flow
through them (EADP takes the tracking cost's gradient through ``unnormalize``).

Dimensions can be left as they are (rot6d: already in [-1, 1], and a rotation's columns
must keep their geometry), and every fitted dimension gets a floor on its range: a
dimension that barely moves in the data (a peg held in the fingers moves about 3 mm in the
tool frame) would otherwise be stretched so far that its sensor noise, and any state the
demonstrations did not visit, lands far outside [-1, 1]. A range below the floor is widened
about its centre to the floor.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["LinearNormalizer"]


class LinearNormalizer(nn.Module):
    """``x -> x * scale + offset`` per last-axis dimension; buffers ``scale``, ``offset``
    and the fitted ``input_min``/``input_max`` (what the data spanned, for the record)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be positive, got {dim}")
        self.dim = int(dim)
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("input_min", torch.full((dim,), -1.0))
        self.register_buffer("input_max", torch.full((dim,), 1.0))

    @classmethod
    def fit(cls, data: torch.Tensor, *, identity: Sequence[int] = (),
            min_range: float | Sequence[float] | torch.Tensor = 0.0) -> "LinearNormalizer":
        """Fit min-max scaling to ``[-1, 1]`` on ``data [..., dim]`` (all leading axes pooled).

        ``identity``: dimensions left unchanged (scale 1, offset 0). ``min_range``: the floor
        on ``max - min``, one value or one per dimension (ignored where ``identity``).
        """
        data = torch.as_tensor(data).detach().to(torch.float64)
        if data.ndim < 1 or data.shape[-1] < 1 or data.numel() == 0:
            raise ValueError(f"cannot fit a normaliser on data of shape {list(data.shape)}")
        if not torch.isfinite(data).all():
            raise ValueError("cannot fit a normaliser on data with NaN or inf")
        dim = data.shape[-1]
        flat = data.reshape(-1, dim)
        lo, hi = flat.min(0).values, flat.max(0).values
        floor = torch.as_tensor(min_range, dtype=torch.float64).expand(dim)
        if (floor < 0).any():
            raise ValueError(f"min_range must be >= 0, got {min_range}")
        centre = 0.5 * (lo + hi)
        half = torch.maximum(0.5 * (hi - lo), 0.5 * floor)
        # a dimension that is exactly constant with no floor maps to 0 with scale 1
        half = torch.where(half > 0, half, torch.ones_like(half))
        scale, offset = 1.0 / half, -centre / half
        keep = torch.zeros(dim, dtype=torch.bool)
        for i in identity:
            if not -dim <= int(i) < dim:
                raise IndexError(f"identity dimension {i} out of range for dim {dim}")
            keep[int(i)] = True
        scale = torch.where(keep, torch.ones_like(scale), scale)
        offset = torch.where(keep, torch.zeros_like(offset), offset)
        n = cls(dim)
        n.scale.copy_(scale)
        n.offset.copy_(offset)
        n.input_min.copy_(lo)
        n.input_max.copy_(hi)
        return n

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> "LinearNormalizer":
        """Rebuild from :meth:`state_dict` (a ``ValueError`` if a buffer is missing or bad)."""
        missing = [k for k in ("scale", "offset", "input_min", "input_max") if k not in state]
        if missing:
            raise ValueError(f"normaliser state lacks {missing}")
        scale = state["scale"]
        if not isinstance(scale, torch.Tensor) or scale.ndim != 1:
            raise ValueError("normaliser scale must be a 1-D tensor")
        n = cls(scale.shape[0])
        try:
            n.load_state_dict({k: state[k] for k in ("scale", "offset", "input_min", "input_max")})
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"bad normaliser state: {e}") from None
        if not (torch.isfinite(n.scale).all() and torch.isfinite(n.offset).all() and (n.scale > 0).all()):
            raise ValueError("normaliser scale/offset must be finite with scale > 0")
        return n

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected last dimension {self.dim}, got shape {list(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Data units -> normalised (``[-1, 1]`` over the fitted range)."""
        self._check(x)
        return x * self.scale.to(x.dtype) + self.offset.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised -> data units (the inverse of :meth:`normalize`; differentiable)."""
        self._check(x)
        return (x - self.offset.to(x.dtype)) / self.scale.to(x.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"
