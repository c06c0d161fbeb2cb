"""Compiled inference of :class:`~umiable_bench.baselines.unet.ConditionalUnet1D` (numba):
the same network, evaluated layer by layer in float32 without torch's per-operator overhead.

At batch 1 the denoiser's tensors are a few hundred numbers (T = 16, 8, 4 waypoints, 32-128
channels): one forward is about 5 M multiply-adds, which the BLAS does in a fraction of a
millisecond, but eager torch spends about 6 ms on it in some 400 operator calls (its slow
1-D convolution path, GroupNorm, Mish, FiLM, the views between them). Here a convolution
is one output-stationary loop (``conv1d``), and GroupNorm, the FiLM scale and bias, Mish and
the residual sum are one fused loop over the layer's output (``norm_mish``); the whole
forward is one compiled call that runs the layers in order (``run_program``). A shipped
network's forward at batch 1: 0.67 ms, against 0.89 ms with the kernels called layer by layer
from Python and the convolution taking one input channel a pass (the same bits).

Only inference: no autograd (the sampler runs the network under ``no_grad``; guidance
differentiates the tracking cost, never the network). The results equal torch's within
float32 rounding (the sums run in another order); ``tests/test_fast_unet.py`` holds them to
that. The mathematics is the network's own (``unet.py``); this file only executes it.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def conv1d(x, W, b, stride, pad, out):
    """torch's ``Conv1d`` on channel-last arrays: ``x (B, T, C)``, ``W (K, C, O)`` (torch's
    ``(O, C, K)`` transposed), ``out (B, T_out, O)``; ``out[n, t] = b + sum_(k, c)
    x[n, t * stride + k - pad, c] W[k, c]``, zero outside the sequence, the sum taken in
    ``(k, c)`` order. Output-stationary: the innermost loop runs along the output channels,
    contiguous in ``W`` and ``out``, so it vectorises; four input channels a pass, each output
    still summed term by term in the same order (so the same bits as one channel a pass),
    with a quarter of the loads and stores of the output row (1.5x faster at these sizes)."""
    B, T, C = x.shape
    K, O = W.shape[0], W.shape[2]
    T_out = out.shape[1]
    C4 = C - C % 4
    for n in range(B):
        for t in range(T_out):
            row = out[n, t]
            for o in range(O):
                row[o] = b[o]
            for k in range(K):
                s = t * stride + k - pad
                if s < 0 or s >= T:
                    continue
                xs = x[n, s]
                for c in range(0, C4, 4):
                    a0, a1, a2, a3 = xs[c], xs[c + 1], xs[c + 2], xs[c + 3]
                    w0, w1, w2, w3 = W[k, c], W[k, c + 1], W[k, c + 2], W[k, c + 3]
                    for o in range(O):
                        row[o] = (((row[o] + a0 * w0[o]) + a1 * w1[o]) + a2 * w2[o]) + a3 * w3[o]
                for c in range(C4, C):
                    a = xs[c]
                    w = W[k, c]
                    for o in range(O):
                        row[o] += a * w[o]


@njit(**_OPT)
def conv_transpose1d(x, W, b, stride, pad, out):
    """torch's ``ConvTranspose1d`` channel-last: ``out[n, t * stride - pad + k] += x[n, t, c]
    W[k, c]`` with ``W (K, C, O)`` (torch's ``(C, O, K)`` transposed)."""
    B, T, C = x.shape
    K, O = W.shape[0], W.shape[2]
    T_out = out.shape[1]
    for n in range(B):
        for s in range(T_out):
            for o in range(O):
                out[n, s, o] = b[o]
            for k in range(K):
                # s = t * stride - pad + k for an input time t
                num = s + pad - k
                if num < 0 or num % stride:
                    continue
                t = num // stride
                if t >= T:
                    continue
                for c in range(C):
                    a = x[n, t, c]
                    for o in range(O):
                        out[n, s, o] += a * W[k, c, o]


@njit(**_OPT)
def _mish(v):
    """torch's Mish ``v tanh(softplus(v))`` with one exponential: for ``e = exp(v)``,
    ``tanh(log(1 + e)) = e (e + 2) / (e (e + 2) + 2)``; the identity above 20, as torch's
    softplus."""
    if v > 20.0:
        return v
    e = math.exp(v)
    n = e * (e + 2.0)
    return v * n / (n + 2.0)


@njit(**_OPT)
def _group_stats(h, n, g, per, eps):
    """Mean and inverse standard deviation (biased, as GroupNorm) of channels
    ``g * per : (g + 1) * per`` of sample ``n`` of ``h (B, T, O)``, summed in float64."""
    T = h.shape[1]
    mean = 0.0
    for t in range(T):
        for o in range(g * per, (g + 1) * per):
            mean += h[n, t, o]
    mean /= per * T
    var = 0.0
    for t in range(T):
        for o in range(g * per, (g + 1) * per):
            d = h[n, t, o] - mean
            var += d * d
    return mean, 1.0 / math.sqrt(var / (per * T) + eps)


@njit(**_OPT)
def norm_mish(h, gamma, beta, groups, eps, film, c0, residual):
    """In place on ``h (B, T, O)``: GroupNorm (``groups`` groups, affine), Mish, then per
    sample FiLM, ``scale * h + bias`` with ``scale`` the columns ``c0 : c0 + O`` of
    ``film (B, rows)`` and ``bias`` the next ``O`` (skipped when ``film`` has no columns:
    scale 1 and bias 0, exactly), then ``+ residual`` (skipped when it has no rows): the
    stages of a residual block's first and second convolution and of the head's."""
    B, T, O = h.shape
    per = O // groups
    use_film, use_res = film.shape[1] > 0, residual.shape[0] > 0
    for n in range(B):
        for g in range(groups):
            mean, inv = _group_stats(h, n, g, per, eps)
            for o in range(g * per, (g + 1) * per):
                a = np.float32(gamma[o] * inv)
                c = np.float32(beta[o] - mean * a)
                sc, bi = np.float32(1.0), np.float32(0.0)
                if use_film:
                    sc, bi = film[n, c0 + o], film[n, c0 + O + o]
                for t in range(T):
                    v = sc * _mish(h[n, t, o] * a + c) + bi
                    if use_res:
                        v += residual[n, t, o]
                    h[n, t, o] = v


@njit(**_OPT)
def mish_inplace(a):
    flat = a.reshape(-1)
    for i in range(flat.size):
        flat[i] = _mish(flat[i])


# the operations of a forward program (``run_program``), one row each:
# (op, a, b, out, layer, c0); layer indexes the convolutions (CONV, CONV_T) or the norms (NORM)
CONV, CONV_T, NORM, CONCAT = 0, 1, 2, 3


@njit(**_OPT)
def run_program(prog, bufs, W, b, stride, pad, gamma, beta, groups, eps, film):
    """A whole forward in one call: the rows of ``prog`` in order, each the layer kernel above
    on the buffers it names (``bufs``, a list of ``(B, T, C)`` arrays; the input is written to
    its first one before, the output is read from its last one after):

    - ``CONV`` / ``CONV_T``: ``bufs[out] = conv(bufs[a])`` with convolution ``layer``;
    - ``NORM``: ``norm_mish`` in place on ``bufs[a]`` with norm ``layer``, the FiLM columns from
      ``c0`` (none where ``c0 < 0``) and the residual ``bufs[b]`` (none where ``b < 0``);
    - ``CONCAT``: ``bufs[out] = [bufs[a], bufs[b]]`` along the channels.

    The kernels and their order are those of the layer-by-layer evaluation, so the result is
    the same bits; what goes is the interpreter between ~70 kernel calls."""
    no_film = np.zeros((film.shape[0], 0), np.float32)
    no_res = np.zeros((0, 1, 1), np.float32)
    for r in range(prog.shape[0]):
        op, a, bb, out, layer, c0 = prog[r, 0], prog[r, 1], prog[r, 2], prog[r, 3], prog[r, 4], prog[r, 5]
        if op == CONV:
            conv1d(bufs[a], W[layer], b[layer], stride[layer], pad[layer], bufs[out])
        elif op == CONV_T:
            conv_transpose1d(bufs[a], W[layer], b[layer], stride[layer], pad[layer], bufs[out])
        elif op == NORM:
            f = film if c0 >= 0 else no_film
            res = bufs[bb] if bb >= 0 else no_res
            norm_mish(bufs[a], gamma[layer], beta[layer], groups[layer], eps[layer], f, max(c0, 0), res)
        else:
            x, y, z = bufs[a], bufs[bb], bufs[out]
            ca = x.shape[2]
            for n in range(z.shape[0]):
                for t in range(z.shape[1]):
                    for c in range(ca):
                        z[n, t, c] = x[n, t, c]
                    for c in range(y.shape[2]):
                        z[n, t, ca + c] = y[n, t, c]
