"""A trained :class:`~umiable_bench.baselines.unet.ConditionalUnet1D` as a compiled inference
function (``unet_kernels``): ``CompiledUnet(unet)(sample, timestep, global_cond)`` is
``unet(sample, timestep, global_cond)`` under ``no_grad``, within float32 rounding.

The weights are copied out of the module when it is built (a later change to the module's
parameters is not seen: build it again, as :meth:`DiffusionPolicy.compiled_unet` does when
the parameters change). Per call, the FiLM scales and biases of all twelve residual blocks
come from one GEMM (their linear maps stacked), and the diffusion step's embedding is
computed once per step value by the module's own encoder and kept. Output buffers are kept
per layer and input shape.

The first call in a process compiles the kernels (about 5-10 s) or loads them from numba's
cache (under a second): next to the module, or, where that is read-only (an installed
wheel), numba's user-wide cache (``$NUMBA_CACHE_DIR``); a worker pays it once.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from umiable_bench.baselines import unet_kernels as kern
from umiable_bench.baselines.unet import ConditionalUnet1D, _FiLMResidualBlock

__all__ = ["CompiledUnet"]

_NONE2, _NONE3 = np.zeros((1, 0), np.float32), np.zeros((0, 1, 1), np.float32)  # "no FiLM", "no residual"

def _f32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)


class _Conv:
    """A ``Conv1d`` (optionally followed by its block's GroupNorm) as flat arrays."""

    def __init__(self, conv: nn.Conv1d, norm: nn.GroupNorm | None = None) -> None:
        if conv.dilation != (1,) or conv.groups != 1:
            raise ValueError(f"only plain convolutions compile, got {conv}")
        self.O, self.C, self.K = conv.weight.shape
        self.W = _f32(conv.weight.permute(2, 1, 0))  # (K, C, O)
        self.b = _f32(conv.bias)
        self.stride, self.pad = conv.stride[0], conv.padding[0]
        self._out: dict[tuple, np.ndarray] = {}  # the output buffer per input shape
        if norm is not None:
            self.gamma, self.beta = _f32(norm.weight), _f32(norm.bias)
            self.groups, self.eps = norm.num_groups, float(norm.eps)

    def t_out(self, T: int) -> int:
        return (T + 2 * self.pad - self.K) // self.stride + 1

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = self._out.get(x.shape)
        if out is None:
            out = self._out[x.shape] = np.empty((x.shape[0], self.t_out(x.shape[1]), self.O), np.float32)
        kern.conv1d(x, self.W, self.b, self.stride, self.pad, out)
        return out


class _Block:
    """A FiLM residual block; its FiLM rows are a slice of the network's stacked FiLM GEMM."""

    def __init__(self, block: _FiLMResidualBlock, film_rows: slice) -> None:
        self.conv1 = _Conv(block.conv1[0], block.conv1[1])
        self.conv2 = _Conv(block.conv2[0], block.conv2[1])
        self.residual = _Conv(block.residual) if isinstance(block.residual, nn.Conv1d) else None
        self.c_out, self.rows = block.c_out, film_rows

    def __call__(self, x: np.ndarray, film: np.ndarray) -> np.ndarray:
        c1 = self.conv1
        h = c1(x)
        kern.norm_mish(h, c1.gamma, c1.beta, c1.groups, c1.eps, film, self.rows.start, _NONE3)
        res = self.residual(x) if self.residual is not None else x
        h2 = self.conv2(h)
        c2 = self.conv2
        kern.norm_mish(h2, c2.gamma, c2.beta, c2.groups, c2.eps, _NONE2, 0, res)
        return h2


class _ConvTranspose:
    def __init__(self, conv: nn.ConvTranspose1d) -> None:
        if conv.dilation != (1,) or conv.groups != 1 or conv.output_padding != (0,):
            raise ValueError(f"only plain transposed convolutions compile, got {conv}")
        self.C, self.O, self.K = conv.weight.shape
        self.W, self.b = _f32(conv.weight.permute(2, 0, 1)), _f32(conv.bias)  # (K, C, O)
        self.stride, self.pad = conv.stride[0], conv.padding[0]
        self._out: dict[tuple, np.ndarray] = {}

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = self._out.get(x.shape)
        if out is None:
            T_out = (x.shape[1] - 1) * self.stride - 2 * self.pad + self.K
            out = self._out[x.shape] = np.empty((x.shape[0], T_out, self.O), np.float32)
        kern.conv_transpose1d(x, self.W, self.b, self.stride, self.pad, out)
        return out


class CompiledUnet:
    """Inference of ``unet`` by compiled kernels; call it as the module (no autograd)."""

    def __init__(self, unet: ConditionalUnet1D) -> None:
        self.input_dim, self.global_cond_dim = unet.input_dim, unet.global_cond_dim
        self.n_down = unet.n_down
        self._step_encoder = unet.step_encoder
        blocks: list[_FiLMResidualBlock] = []
        for res1, res2, _ in unet.down:
            blocks += [res1, res2]
        blocks += list(unet.mid)
        for res1, res2, _ in unet.up:
            blocks += [res1, res2]
        # every block's FiLM, Linear(Mish(cond)), stacked row-wise into one map; Mish acts per
        # element, so the map splits into the step embedding's part (kept per step value, with
        # the bias) and the observations' part (kept while the observations repeat)
        W = _f32(torch.cat([b.film[1].weight for b in blocks], dim=0).T)  # (cond_dim, rows)
        dsed = W.shape[0] - self.global_cond_dim
        self.film_W_step, self.film_W_obs = W[:dsed].copy(), W[dsed:].copy()
        self.film_b = _f32(torch.cat([b.film[1].bias for b in blocks]))
        self._step_film: dict[int, np.ndarray] = {}
        self._obs_film: tuple[np.ndarray, np.ndarray] | None = None
        compiled, start = [], 0
        for b in blocks:
            rows = slice(start, start + 2 * b.c_out)
            compiled.append(_Block(b, rows))
            start = rows.stop
        it = iter(compiled)
        self.down = [(next(it), next(it), None if isinstance(d, nn.Identity) else _Conv(d)) for _, _, d in unet.down]
        self.mid = [next(it) for _ in unet.mid]
        self.up = [(next(it), next(it), _ConvTranspose(u)) for _, _, u in unet.up]
        self.head_conv = _Conv(unet.head[0][0], unet.head[0][1])
        self.head_out = _Conv(unet.head[1])

    def step_film(self, k: int) -> np.ndarray:
        """The FiLM rows' step part for diffusion step ``k``: ``Mish(emb(k)) W_step + b``, the
        embedding by the module's own encoder."""
        f = self._step_film.get(k)
        if f is None:
            with torch.no_grad():
                e = _f32(self._step_encoder(torch.tensor([k])))
            kern.mish_inplace(e)
            f = self._step_film[k] = (e @ self.film_W_step + self.film_b)[0]
        return f

    def obs_film(self, cond: np.ndarray) -> np.ndarray:
        """``Mish(cond) W_obs`` (B, rows), kept for the last observations seen (a sampling call
        evaluates the network 16 times on the same ones)."""
        last = self._obs_film
        if last is not None and last[0].shape == cond.shape and np.array_equal(last[0], cond):
            return last[1]
        m = cond.copy()
        kern.mish_inplace(m)
        f = m @ self.film_W_obs
        self._obs_film = (cond.copy(), f)
        return f

    def __call__(self, sample: torch.Tensor, timestep, global_cond: torch.Tensor) -> torch.Tensor:
        if sample.ndim != 3 or sample.shape[-1] != self.input_dim:
            raise ValueError(f"sample must be [B, T, {self.input_dim}], got {list(sample.shape)}")
        B, T = sample.shape[:2]
        if T % (2 ** self.n_down):
            raise ValueError(f"sequence length {T} is not divisible by 2**{self.n_down}")
        if tuple(global_cond.shape) != (B, self.global_cond_dim):
            raise ValueError(f"global_cond must be [{B}, {self.global_cond_dim}], got {list(global_cond.shape)}")
        k = torch.as_tensor(timestep).reshape(-1)
        ks = [int(v) for v in k.tolist()]
        if len(ks) == 1:
            ks = ks * B
        if len(ks) != B:
            raise ValueError(f"timestep must be a scalar or [{B}], got {list(k.shape)}")
        film = self.obs_film(np.ascontiguousarray(global_cond.detach().cpu().numpy(), dtype=np.float32))
        if all(kn == ks[0] for kn in ks):
            film = film + self.step_film(ks[0])
        else:
            film = film + np.stack([self.step_film(kn) for kn in ks])
        x = np.ascontiguousarray(sample.detach().cpu().numpy(), dtype=np.float32)  # (B, T, C): channel-last
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, film), film)
            skips.append(x)
            if down is not None:
                x = down(x)
        skips.pop(0)
        for res in self.mid:
            x = res(x, film)
        for res1, res2, up in self.up:
            x = np.concatenate([x, skips.pop()], axis=2)
            x = up(res2(res1(x, film), film))
        c = self.head_conv
        h = c(x)
        kern.norm_mish(h, c.gamma, c.beta, c.groups, c.eps, _NONE2, 0, _NONE3)
        out = self.head_out(h)
        return torch.from_numpy(out.copy())
