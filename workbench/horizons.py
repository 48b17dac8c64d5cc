"""Evaluate a CasADi step function over a whole horizon with ``mapaccum``, in chunks.

The one bulk evaluator of sequences (the estimators, the references' pursuit, the plant):
no Python loop runs per sample.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from .compiled import compiled

__all__ = ["CHUNK", "horizons"]

CHUNK = 1024  # samples per map/mapaccum call: building one for a whole horizon costs more


def horizons(cache: dict, key: str, step: ca.Function, n_accum: int, K: int, G: int,
             s0: np.ndarray, seq: Sequence[np.ndarray], const: Sequence[np.ndarray]) -> list:
    """Evaluate ``step`` over K samples with ``mapaccum`` in chunks of :data:`CHUNK`.

    ``cache`` keeps the compiled chunk functions under ``key`` (one per chunk length and
    G). ``seq`` hold one column per sample (``seq[i]`` shape (rows, K·w_i) with w_i columns
    per sample), ``const`` are the same at every sample. G > 1 maps the horizon over
    G initial states ``s0`` (columns). Returns every output, shape (rows, G·K) ordered
    [g0 samples..., g1 samples...].
    """
    widths = [a.shape[1] // K for a in seq]
    outs: list[list[np.ndarray]] = []
    state = s0
    k = 0
    while k < K:
        M = min(CHUNK, K - k)
        fkey = (key, M, G)
        if fkey not in cache:
            body = compiled(step).mapaccum(f"{step.name()}_h{M}", M, n_accum)
            cache[fkey] = body.map(G, "serial") if G > 1 else body
        fn = cache[fkey]
        args = [a[:, k * w:(k + M) * w] for a, w in zip(seq, widths, strict=True)]
        # (with G > 1 the per-sample data of one instance is broadcast to all of them)
        res = fn(state, *args, *const)
        res = [np.array(r) for r in (res if isinstance(res, list | tuple) else [res])]
        # the last accumulated column of each instance is the next chunk's state
        last = np.arange(1, G + 1) * M - 1
        state = res[0][:, last]
        outs.append([r.reshape(r.shape[0], G, M) for r in res])
        k += M
    return [np.concatenate([o[i] for o in outs], axis=2).reshape(outs[0][i].shape[0], -1)
            for i in range(len(outs[0]))]
