"""Loop rolling of an SX function whose outputs repeat one computation per group -> :class:`Rolled`.

A model's output function h(x, u, θ) often computes the same expression once per sensor
(the milli-roller: the roller's dipole field at each of 16 sensors, eq. (16)), written out
by CasADi as 16 copies. :func:`roll` finds that repetition in the expression graph itself,
without knowing the model: for output groups (e.g. the three axes of each sensor) it splits
the graph into

* a shared part ``S(inputs) -> s``: the operations every group depends on (the field and
  dipole at the roller, computed once), and
* one per-group function ``G(inputs, s, c) -> y_g`` that every group evaluates with its own
  constants ``c`` (column g of :attr:`Rolled.table`: the sensor's offsets in the grid),

so that y_g = G(inputs, S(inputs), c_g) for every g, operation for operation. The code
generator then evaluates G in a loop (``casadi.Function.map``) instead of writing it out
once per group. Only a graph where every group's private operations are the same sequence
(same operations, same wiring, the same shared values and inputs, constants free to
differ) is rolled; anything else gives None and the caller keeps the unrolled function.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Rolled", "roll"]

_LEAF = (ca.OP_INPUT, ca.OP_CONST)


@dataclass(frozen=True)
class Rolled:
    """``fn``'s output group g is ``per_group(*inputs, shared(*inputs), table[:, g])``.

    Attributes
    ----------
    shared : casadi.Function
        ``(inputs of fn) -> s[n_s]``, SX.
    per_group : casadi.Function
        ``(inputs of fn, s[n_s], c[n_c]) -> y_g[k]``, SX.
    table : numpy.ndarray, shape (n_c, n_groups)
        The constants that differ between groups, one column per group.
    groups : tuple of tuple of int
        Output indices of each group (k each).
    """

    shared: ca.Function
    per_group: ca.Function
    table: np.ndarray
    groups: tuple[tuple[int, ...], ...]


class _NotRolled(Exception):
    pass


def _algorithm(fn: ca.Function):
    """The instructions of ``fn`` as the model built it (no ``cse``: each group keeps its
    own copy of what it computes), one work slot per instruction."""
    F = ca.Function("roll", fn.sx_in(), fn.call(fn.sx_in()), {"live_variables": False})
    n = F.n_instructions()
    ops = [F.instruction_id(k) for k in range(n)]
    ins = [list(F.instruction_input(k)) for k in range(n)]
    outs = [list(F.instruction_output(k)) for k in range(n)]
    consts = [F.instruction_constant(k) if ops[k] == ca.OP_CONST else None for k in range(n)]
    return ops, ins, outs, consts


def roll(fn: ca.Function, groups, point) -> Rolled | None:
    """Split ``fn`` (SX, one dense column output) into a shared part and a rolled per-group
    function (see the module docstring), or None if the groups are not one computation.

    Parameters
    ----------
    fn : casadi.Function
        SX function with one output column of length n_y.
    groups : sequence of sequences of int
        At least two groups of output indices, all of one size, together every output
        once.
    point : sequence
        Values of ``fn``'s inputs at which the rolled form is checked against ``fn``
        (equal bit for bit: it is the same sequence of operations).
    """
    groups = tuple(tuple(int(i) for i in g) for g in groups)
    ny = fn.size1_out(0)
    if (fn.n_out() != 1 or fn.size2_out(0) != 1 or len(groups) < 2
            or len({len(g) for g in groups}) != 1
            or sorted(i for g in groups for i in g) != list(range(ny))
            or not fn.sparsity_out(0).is_dense() or not fn.is_a("SXFunction")):
        return None
    ops, ins, outs, consts = _algorithm(fn)
    producer, out_src = {}, {}
    for k, op in enumerate(ops):
        if op == ca.OP_OUTPUT:
            out_src[outs[k][1]] = ins[k][0]
        else:
            if outs[k][0] in producer:       # one write per slot without live variables
                return None
            producer[outs[k][0]] = k
    if len(out_src) != ny:
        return None

    def operands(k):
        return [] if ops[k] in _LEAF else [producer[w] for w in ins[k]]

    cones = []
    for g in groups:
        seen, stack = set(), [producer[out_src[i]] for i in g]
        while stack:
            k = stack.pop()
            if k not in seen:
                seen.add(k)
                stack.extend(operands(k))
        cones.append(seen)
    # inputs and constants are copied into each group at each use, never shared values
    common = {k for k in set.intersection(*cones) if ops[k] not in _LEAF}
    sigs, values = [], []
    for g in groups:
        sig, vals, loc = [], [], {}

        def ref(k, sig=sig, vals=vals, loc=loc):
            if ops[k] == ca.OP_CONST:
                return ("c", consts[k])       # its value goes to vals where it is used
            if ops[k] == ca.OP_INPUT:
                return ("i", *ins[k])
            if k in common:
                return ("s", k)
            if k not in loc:
                if len(ins[k]) not in (1, 2):
                    raise _NotRolled
                args = tuple(ref(p) for p in operands(k))
                loc[k] = len(sig)
                sig.append((ops[k], *_take_consts(args, vals)))
            return ("p", loc[k])

        try:
            outs_g = _take_consts(tuple(ref(producer[out_src[i]]) for i in g), vals)
        except (_NotRolled, RecursionError):
            return None
        sig.append(outs_g)
        sigs.append(sig)
        values.append(vals)
    if any(s != sigs[0] for s in sigs[1:]) or len({len(v) for v in values}) != 1:
        return None
    values = np.array(values, float)                 # (n_groups, n_consts)
    varying = [j for j in range(values.shape[1]) if np.any(values[:, j] != values[0, j])]
    shared_used = sorted({a[1] for item in sigs[0] for a in item
                          if isinstance(a, tuple) and a[0] == "s"})

    # the shared part: interpret the algorithm on fresh symbols (same operations)
    xs = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    val = {}
    for k, op in enumerate(ops):
        if op == ca.OP_OUTPUT:
            continue
        val[k] = _apply(op, ins[k], consts[k], xs, [val[p] for p in operands(k)])
    shared = ca.Function(f"{fn.name()}_shared", xs, [ca.vertcat(*[val[k] for k in shared_used])],
                         [fn.name_in(i) for i in range(fn.n_in())], ["s"])

    xs2 = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    s = ca.SX.sym("s", len(shared_used))
    c = ca.SX.sym("c", len(varying))
    spos = {k: j for j, k in enumerate(shared_used)}
    cslot = {j: i for i, j in enumerate(varying)}
    consts_iter = iter(range(values.shape[1]))

    def arg(a, loc_val):
        if a[0] == "p":
            return loc_val[a[1]]
        if a[0] == "s":
            return s[spos[a[1]]]
        if a[0] == "i":
            return xs2[a[1]].nz[a[2]]
        j = next(consts_iter)
        return c[cslot[j]] if j in cslot else ca.SX(values[0, j])

    loc_val = []
    for item in sigs[0][:-1]:
        args = [arg(a, loc_val) for a in item[1:]]
        loc_val.append(ca.SX.unary(item[0], args[0]) if len(args) == 1
                       else ca.SX.binary(item[0], args[0], args[1]))
    y_g = ca.vertcat(*[arg(a, loc_val) for a in sigs[0][-1]])
    per_group = ca.Function(f"{fn.name()}_group", [*xs2, s, c], [y_g],
                            [*(fn.name_in(i) for i in range(fn.n_in())), "s", "c"], ["y"])
    table = values[:, varying].T.copy()
    rolled = Rolled(shared, per_group, table, groups)
    if not _same(fn, rolled, point):
        return None
    return rolled


def _take_consts(args, vals):
    """The operands with each constant's value moved to ``vals`` (in operand order)."""
    out = []
    for a in args:
        if a[0] == "c":
            vals.append(a[1])
            a = ("c",)
        out.append(a)
    return tuple(out)


def _apply(op, ins, const, xs, args):
    if op == ca.OP_INPUT:
        return xs[ins[0]].nz[ins[1]]
    if op == ca.OP_CONST:
        return ca.SX(const)
    if len(args) == 1:
        return ca.SX.unary(op, args[0])
    return ca.SX.binary(op, args[0], args[1])


def _same(fn: ca.Function, rolled: Rolled, point) -> bool:
    """The rolled form equals ``fn`` bit for bit at ``point``."""
    want = np.array(fn(*point)).ravel()
    s = rolled.shared(*point)
    got = np.empty_like(want)
    for g, idx in enumerate(rolled.groups):
        got[list(idx)] = np.array(rolled.per_group(*point, s, rolled.table[:, g])).ravel()
    return bool(np.array_equal(want, got, equal_nan=True))
