"""A trained :class:`~umiable_bench.baselines.unet.ConditionalUnet1D` as a compiled inference
function (``unet_kernels``): ``CompiledUnet(unet)(sample, timestep, global_cond)`` is
``unet(sample, timestep, global_cond)`` under ``no_grad``, within float32 rounding.

The weights are copied out of the module when it is built (a later change to the module's
parameters is not seen: build it again, as :meth:`DiffusionPolicy.compiled_unet` does when
the parameters change). The network becomes a program of layer operations (its rows: a
convolution, a GroupNorm-Mish-FiLM-residual stage, a concatenation, each naming its input
and output buffers) that one compiled call runs whole (``unet_kernels.run_program``). Per
call, the FiLM scales and biases of all twelve residual blocks come from one GEMM (their
linear maps stacked), and the diffusion step's embedding is computed once per step value by
the module's own encoder and kept. The buffers are kept per input shape.

The first call in a process compiles the kernels (about 5-10 s) or loads them from numba's
cache (under a second): next to the module, or, where that is read-only (an installed
wheel), numba's user-wide cache (``$NUMBA_CACHE_DIR``); a worker pays it once.
"""
from __future__ import annotations

import numpy as np
import torch
from numba.typed import List
from torch import nn

from umiable_bench.baselines import unet_kernels as kern
from umiable_bench.baselines.unet import ConditionalUnet1D, _FiLMResidualBlock

__all__ = ["CompiledUnet"]


def _f32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)


class _Program:
    """The network's layers as flat arrays and the rows that run them (``kern.run_program``);
    buffer 0 is the input, the last buffer the output."""

    def __init__(self, input_dim: int) -> None:
        self.rows: list[tuple[int, int, int, int, int, int]] = []
        self.W, self.b, self.stride, self.pad, self.K = [], [], [], [], []
        self.gamma, self.beta, self.groups, self.eps = [], [], [], []
        self.n_buffers, self.input_dim = 1, input_dim

    def _new(self) -> int:
        self.n_buffers += 1
        return self.n_buffers - 1

    def conv(self, x: int, conv: nn.Conv1d | nn.ConvTranspose1d) -> int:
        if conv.dilation != (1,) or conv.groups != 1 or getattr(conv, "output_padding", (0,)) != (0,):
            raise ValueError(f"only plain (transposed) convolutions compile, got {conv}")
        transposed = isinstance(conv, nn.ConvTranspose1d)
        # (K, C, O) from torch's (O, C, K), or (C, O, K) for a transposed convolution
        self.W.append(_f32(conv.weight.permute(2, 0, 1) if transposed else conv.weight.permute(2, 1, 0)))
        self.b.append(_f32(conv.bias))
        self.stride.append(conv.stride[0])
        self.pad.append(conv.padding[0])
        self.K.append(conv.kernel_size[0])
        out = self._new()
        self.rows.append((kern.CONV_T if transposed else kern.CONV, x, -1, out, len(self.W) - 1, -1))
        return out

    def norm(self, x: int, norm: nn.GroupNorm, film_c0: int = -1, residual: int = -1) -> None:
        self.gamma.append(_f32(norm.weight))
        self.beta.append(_f32(norm.bias))
        self.groups.append(norm.num_groups)
        self.eps.append(float(norm.eps))
        self.rows.append((kern.NORM, x, residual, x, len(self.gamma) - 1, film_c0))

    def concat(self, x: int, y: int) -> int:
        out = self._new()
        self.rows.append((kern.CONCAT, x, y, out, -1, -1))
        return out

    def block(self, x: int, block: _FiLMResidualBlock, film_c0: int) -> int:
        h = self.conv(x, block.conv1[0])
        self.norm(h, block.conv1[1], film_c0=film_c0)
        res = self.conv(x, block.residual) if isinstance(block.residual, nn.Conv1d) else x
        h2 = self.conv(h, block.conv2[0])
        self.norm(h2, block.conv2[1], residual=res)
        return h2

    def freeze(self) -> None:
        self.prog = np.array(self.rows, dtype=np.int64)
        self.args = (List(self.W), List(self.b), np.array(self.stride, np.int64), np.array(self.pad, np.int64),
                     List(self.gamma), List(self.beta), np.array(self.groups, np.int64),
                     np.array(self.eps, np.float64))

    def buffers(self, B: int, T: int) -> tuple[List, np.ndarray, np.ndarray]:
        """Fresh buffers for input ``(B, T, input_dim)``, each row's output shape: the typed
        list the program reads and, as plain arrays (the same memory; indexing a typed list
        from Python costs a compiled call), its input and output buffers."""
        shapes = [(T, self.input_dim)] + [None] * (self.n_buffers - 1)
        for op, a, b, out, layer, _ in self.rows:
            Ta, Ca = shapes[a]
            if op == kern.CONV:
                shapes[out] = ((Ta + 2 * self.pad[layer] - self.K[layer]) // self.stride[layer] + 1,
                               self.W[layer].shape[2])
            elif op == kern.CONV_T:
                shapes[out] = ((Ta - 1) * self.stride[layer] - 2 * self.pad[layer] + self.K[layer],
                               self.W[layer].shape[2])
            elif op == kern.CONCAT:
                shapes[out] = (Ta, Ca + shapes[b][1])
        arrays = [np.empty((B, *s), np.float32) for s in shapes]
        return List(arrays), arrays[0], arrays[-1]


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
        c0 = {}  # each block's first FiLM column
        for b in blocks:
            c0[id(b)] = sum(2 * o.c_out for o in blocks[:blocks.index(b)])
        p = self._program = _Program(self.input_dim)
        x, skips = 0, []
        for res1, res2, down in unet.down:
            x = p.block(p.block(x, res1, c0[id(res1)]), res2, c0[id(res2)])
            skips.append(x)
            if not isinstance(down, nn.Identity):
                x = p.conv(x, down)
        skips.pop(0)
        for res in unet.mid:
            x = p.block(x, res, c0[id(res)])
        for res1, res2, up in unet.up:
            x = p.concat(x, skips.pop())
            x = p.conv(p.block(p.block(x, res1, c0[id(res1)]), res2, c0[id(res2)]), up)
        head_conv, head_norm = unet.head[0][0], unet.head[0][1]
        x = p.conv(x, head_conv)
        p.norm(x, head_norm)
        p.conv(x, unet.head[1])
        p.freeze()
        self._buffers: dict[tuple[int, int], tuple[List, np.ndarray, np.ndarray]] = {}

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
        bufs = self._buffers.get((B, T))
        if bufs is None:
            bufs = self._buffers[B, T] = self._program.buffers(B, T)
        program_bufs, x_in, x_out = bufs
        x_in[...] = sample.detach().cpu().numpy()  # (B, T, C): channel-last
        p = self._program
        kern.run_program(p.prog, program_bufs, *p.args, film)
        return torch.from_numpy(x_out.copy())
