"""The coordination QP's KKT solves (the QP itself: ``solver.aladin.coordinators``).

``_Kkt`` is one QP's KKT matrix, assembled once and solved per active-set round (the
working bounds eliminated; later rounds bordered on a kept factorization);
``_block_diag`` puts the areas' blocks on one diagonal; ``EPS_ROW`` is the -eps I on the
working rows.
"""

from __future__ import annotations

import copy
import warnings
from types import SimpleNamespace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def _block_diag(mats: list[sp.spmatrix]) -> sp.coo_matrix:
    """The areas' blocks side by side on the diagonal (``sp.block_diag`` without its
    generic checks: two of these per coordination QP)."""
    rows, cols, vals, r0, c0 = [], [], [], 0, 0
    for m in mats:
        c = m.tocoo()
        rows.append(c.row + r0)
        cols.append(c.col + c0)
        vals.append(c.data)
        r0, c0 = r0 + m.shape[0], c0 + m.shape[1]
    return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(r0, c0))


EPS_ROW = 1e-12  # -eps I on the KKT matrix's working rows


class _Kkt:
    """One coordination QP's KKT matrix, assembled once; each active-set round adds its
    working rows of M (taken straight from M's CSR arrays) and solves.

    [H   A'     C'  U ]
    [A   -I/mu  0   0 ]   C = [J_eq; M_W], -eps I on C's block (keeps the matrix regular
    [C   0      0   0 ]   when working rows are linearly dependent, at no visible cost in
    [U'  0      0   -I]   accuracy)

    The flipped Hessian comes as H + U U' (``solver.condense.flip_split``: its blocks'
    own entries and a low-rank correction), carried by the extra unknowns w = U' dy of
    the last rows: eliminating w gives back H + U U' exactly, without its dense blocks
    (the 1,000-bus feeder's first KKT matrix: 0.66 M entries instead of 2.25 M, factored
    in 0.57 s instead of 1.5 s). Callers see the solution without w.

    The working rows that are bounds (M's identity rows) are first not added: their
    variables are fixed at the limit and eliminated, their columns moved to the right-hand
    side, and each bound's multiplier is the residual of its variable's row (on the
    lebanon13 day a third of the variables sit at a bound, so the factored matrix is a
    third smaller). A working set that holds more than it can (dependent or inconsistent
    rows, met in the guessing rounds) shows as multipliers past ``KAPPA_WHOLE`` (1e17 on
    case1354pegase's first QPs, 2e14 in 4 of the lebanon13 day's first 1,205 solves); it
    is solved again with the bounds as rows, whose -eps I then spreads the conflict over
    them too, as before the elimination. Not in the guessing rounds (``whole=False``):
    there the whole solve's multipliers stayed at 1e10-1e14 too (14 of case1354pegase's
    QP solves at T = 1), and at T = 5 those solves were 27 % of its run; without them the
    iterates are the same (every case measured, the lebanon13 day, the random partitions).
    """

    KAPPA_WHOLE = 1e8  # -eps kappa then moves a row by 1e-4
    # SuperLU's column ordering: COLAMD (its default), and from ORDERING_FROM rows minimum
    # degree on A'A. With the low-rank columns, the 1,000-bus feeder's first KKT matrix
    # (23,566 rows) factors in 0.57 s with 5.6 M entries in L + U by MMD_ATA; COLAMD took
    # 1.5 s and 14 M (MMD on A' + A: 128 s). case1354pegase's (6,775 rows): the first
    # alone 0.70 s against 0.53 s, but its first 6 QPs 22.9 s against 28.8 s with COLAMD.
    # Below, MMD_ATA's own cost shows: case300 in 8 areas at T = 1 (1,609 rows) 27 ms
    # against 13 ms.
    ORDERING_FROM = 5000

    def __init__(self, h: sp.spmatrix, u: sp.spmatrix, a: sp.spmatrix, j_eq: sp.spmatrix,
                 m_rows: sp.csr_matrix, mu: np.ndarray) -> None:
        n, nc, ne, r = h.shape[0], a.shape[0], j_eq.shape[0], u.shape[1]
        hc, ac, ec, uc = h.tocoo(), a.tocoo(), j_eq.tocoo(), u.tocoo()
        ext = n + nc + ne
        diag = np.arange(n, ext + r)
        self.rows = np.concatenate([hc.row, n + ac.row, ac.col, n + nc + ec.row, ec.col,
                                    uc.row, ext + uc.col, diag])
        self.cols = np.concatenate([hc.col, ac.col, n + ac.row, ec.col, n + nc + ec.row,
                                    ext + uc.col, uc.row, diag])
        self.vals = np.concatenate([hc.data, ac.data, ac.data, ec.data, ec.data, uc.data,
                                    uc.data, np.r_[-1.0 / mu, np.full(ne, -EPS_ROW),
                                                   -np.ones(r)]])
        self.n, self.nc, self.ext, self.base = n, nc, ext, ext + r
        self.n_ineq = m_rows.shape[0] - n  # M's rows before its identity rows
        self.m = m_rows
        self._base: SimpleNamespace | None = None  # the factors later solves border
        # The whole solves (the working bounds as rows too): the same solves on a copy
        # that eliminates none, with its own base, so that they are bordered as well.
        self._whole: _Kkt | None = None

    def solve(self, act: np.ndarray, rhs: np.ndarray, whole: bool = True) -> np.ndarray:
        """Solve with the rows ``act`` of M as working rows; regularize (delta I on H,
        -1e-10 I on C) if the matrix is singular; ``whole``: solve again with the bounds
        as rows where the multipliers exceed KAPPA_WHOLE. ``rhs`` and the solution are laid out as
        the whole KKT system's: [dy, consensus, J_eq multipliers, act's multipliers]."""
        ext, base = self.ext, self.base
        rhs = np.r_[rhs[:ext], np.zeros(base - ext), rhs[ext:]]  # w's rows: w - u' dy = 0
        def without_w(sol: np.ndarray) -> np.ndarray:
            return np.r_[sol[:ext], sol[base:]]

        try:
            sol = without_w(self._reduced(act, rhs))
            if not whole or np.max(np.abs(sol[self.n + self.nc :]),
                                   initial=0.0) <= self.KAPPA_WHOLE:
                return sol
        except RuntimeError:  # singular even regularized: the whole system's -eps may hold
            pass
        if self._whole is None:
            self._whole = copy.copy(self)
            self._whole.n_ineq = self.m.shape[0]  # every working row a row, none eliminated
            self._whole._base = None
        return without_w(self._whole._reduced(act, rhs))

    def _with_rows(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The matrix's entries with the rows ``act`` of M added (both triangles, -eps I)."""
        m, base = self.m, self.base
        start = m.indptr[act]
        count = m.indptr[act + 1] - start
        at = base + np.repeat(np.arange(act.size), count)
        idx = np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())
        cols, vals = m.indices[idx], m.data[idx]
        w = base + np.arange(act.size)
        return (np.concatenate([self.rows, at, cols, w]),
                np.concatenate([self.cols, cols, at, w]),
                np.concatenate([self.vals, vals, vals, np.full(act.size, -EPS_ROW)]))

    def _reduced(self, act: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """The solve with the working bounds' variables fixed and eliminated: by the
        Schur complement on the base factorization where there is one (``_schur``), else
        factored anew, which becomes the base."""
        n, base = self.n, self.base
        bound = act >= self.n_ineq
        pos_g, pos_b = np.flatnonzero(~bound), np.flatnonzero(bound)
        fix = act[bound] - self.n_ineq
        rows, cols, vals = self._with_rows(act[~bound])
        b = np.r_[rhs[:base], rhs[base + pos_g]]
        # The unknowns without the fixed variables.
        keep = np.ones(base + pos_g.size, dtype=bool)
        keep[fix] = False
        kr = keep[rows]
        x = None if self._base is None else self._schur(act[~bound], fix, rhs[base + pos_b], b,
                                                        (rows, cols, vals))
        if x is None:
            new = np.cumsum(keep) - 1  # renumbered
            x = np.zeros(keep.size)
            x[fix] = rhs[base + pos_b]
            kc = keep[cols]
            moved = kr & ~kc
            b = b - np.bincount(rows[moved], vals[moved] * x[cols[moved]], minlength=b.size)
            inner = kr & kc
            dim = int(keep.sum())
            kkt0 = sp.csc_matrix((vals[inner], (new[rows[inner]], new[cols[inner]])),
                                 shape=(dim, dim))
            x[keep], lu = self._factored(kkt0, b[keep], n - fix.size)
            if lu is not None and dim >= self.SCHUR_FROM:  # the base of later solves
                self._base = SimpleNamespace(
                    g=act[~bound], fix=fix, lu=lu, keep=keep, new=new, cache={},
                    csc=sp.csc_matrix((vals, (rows, cols)), shape=(keep.size, keep.size)))
        out = np.empty(base + act.size)
        out[:base] = x[:base]
        out[base + pos_g] = x[base:]
        # A bound's multiplier closes its variable's row: K_j x + kappa_j = rhs_j.
        row = ~kr
        k_x = np.bincount(rows[row], vals[row] * x[cols[row]], minlength=keep.size)
        out[base + pos_b] = rhs[fix] - k_x[fix]
        return out

    def _factored(
        self, kkt0: sp.csc_matrix, b: np.ndarray, n_free: int
    ) -> tuple[np.ndarray, spla.SuperLU | None]:
        """The sparse solve, regularized (delta on the n_free variables' diagonal, -1e-10
        on the rows) while the matrix is singular, and the LU factors of the matrix as
        given (None where it had to be regularized)."""
        dim = kkt0.shape[0]
        delta = 0.0
        for _attempt in range(8):
            if delta:
                reg = np.r_[np.full(n_free, delta), np.zeros(self.nc),
                            np.full(dim - n_free - self.nc, -1e-10)]
                kkt = (kkt0 + sp.diags(reg, format="csc")).tocsc()
            else:
                kkt = kkt0
            with warnings.catch_warnings():
                warnings.simplefilter("error", spla.MatrixRankWarning)
                try:
                    lu = spla.splu(kkt, permc_spec="MMD_ATA" if dim >= self.ORDERING_FROM
                                   else "COLAMD")
                    sol = lu.solve(b)
                    if np.all(np.isfinite(sol)):
                        return sol, None if delta else lu
                except (RuntimeError, spla.MatrixRankWarning):
                    pass
            delta = 1e-8 if delta == 0 else delta * 100
        raise RuntimeError("the coordination QP's KKT system is singular")

    # Working sets that differ from the base's by more than SCHUR_MAX rows are factored
    # anew (and become the base); a Schur solve whose backward error is past SCHUR_TOL
    # too (the Schur complement ill-conditioned: dependent rows).
    SCHUR_MAX = 120
    SCHUR_TOL = 1e-12
    # Below SCHUR_FROM rows a factorization costs less than the bordering's bookkeeping
    # (case118 in 4 areas, 757 rows: 1 ms against 4 ms).
    SCHUR_FROM = 3000

    def _schur(
        self, g: np.ndarray, fix: np.ndarray, fix_val: np.ndarray, b: np.ndarray,
        coo: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> np.ndarray | None:
        """The reduced solve of the working set (general rows ``g``, bounds holding the
        variables ``fix`` at ``fix_val``; ``b`` the right-hand side over the unknowns before
        the elimination, ``coo`` the matrix's entries there) by the Schur complement on the
        base's factors: the base's system bordered with one unknown per change (Nocedal
        & Wright, sec. 16.5). A general row added: its multiplier, with the row's entries
        and -eps. A base row dropped: an unknown nu in its own equation and the equation
        kappa = 0. A bound added: its multiplier, with dy_j = value. A bound dropped: its
        variable back, with its column. Per active-set round, triangular solves with the
        base's factors instead of a factorization (kept per change: a round adds one or a
        few). The solution in the layout of the unknowns before elimination (the fixed
        variables at their values); None where it differs from the base by more than
        ``SCHUR_MAX`` changes or its backward error is past ``SCHUR_TOL``."""
        bs, base = self._base, self.base
        held = np.isin(g, bs.g)  # the working set's general rows that the base holds too
        kept = np.isin(bs.g, g)  # the base's general rows that the working set keeps
        g_add, g_del = g[~held], bs.g[~kept]
        add_at = base + np.flatnonzero(~held)  # the added rows' multipliers, in x
        del_at = base + np.flatnonzero(~kept)  # the dropped rows', among the base's unknowns
        order = np.argsort(bs.g)
        held_at = base + order[np.searchsorted(bs.g, g[held], sorter=order)]  # the held rows'
        fix_add = fix[~np.isin(fix, bs.fix)]
        fix_del = bs.fix[~np.isin(bs.fix, fix)]
        keys = ([("g", int(r)) for r in g_add] + [("nu", int(r)) for r in g_del]
                + [("b", int(j)) for j in fix_add] + [("x", int(j)) for j in fix_del])
        spots = np.r_[add_at, del_at, fix_add, fix_del]  # each change's unknown or equation
        k = len(keys)
        if k > self.SCHUR_MAX:
            return None
        val = dict(zip(fix.tolist(), fix_val, strict=True))
        both = np.array([j for j in bs.fix.tolist() if j in val], dtype=int)
        still = set(both.tolist())  # the variables fixed in the base and still
        x_both = np.array([val[j] for j in both.tolist()])
        dim_b = int(bs.keep.sum())
        # The base's right-hand side: b over its unknowns (a dropped row's: 0, as its nu
        # takes up the equation), less the still-fixed variables' columns.
        b_base = np.zeros(bs.keep.size)
        b_base[:base] = b[:base]
        b_base[held_at] = b[base + np.flatnonzero(held)]
        x_fixed = np.zeros(bs.keep.size)
        x_fixed[both] = x_both
        b_base -= bs.csc @ x_fixed
        b_p = b_base[bs.keep]
        # The border: E (base unknowns x changes) and F (changes x changes), and the
        # changes' right-hand side.
        m = self.m
        e_cols, f = [], np.zeros((k, k))
        b_q = np.zeros(k)
        free = {int(j): g_add.size + g_del.size + fix_add.size + i
                for i, j in enumerate(fix_del)}
        for i, (key, at) in enumerate(zip(keys, spots.tolist(), strict=True)):
            kind, j = key
            cached = bs.cache.get(key)
            col = None if cached is None else cached[0]
            if kind == "g":  # a general row: m_r dy - eps kappa_r = limit
                lo, hi = m.indptr[j], m.indptr[j + 1]
                idx, v = m.indices[lo:hi], m.data[lo:hi]
                f[i, i] = -EPS_ROW
                b_q[i] = b[at]
                for jj, vv in zip(idx.tolist(), v.tolist(), strict=True):
                    if jj in free:
                        f[i, free[jj]] = f[free[jj], i] = vv
                    elif jj in still:
                        b_q[i] -= vv * val[jj]
                if col is None:
                    in_p = bs.keep[idx]
                    col = sp.csc_matrix((v[in_p], (bs.new[idx[in_p]], np.zeros(in_p.sum(), int))),
                                        shape=(dim_b, 1))
            elif kind == "nu":  # a dropped row: kappa_r = 0
                if col is None:
                    col = sp.csc_matrix(([1.0], ([bs.new[at]], [0])), shape=(dim_b, 1))
            elif kind == "b":  # a bound added: dy_j = value
                b_q[i] = val[j]
                if col is None:
                    col = sp.csc_matrix(([1.0], ([bs.new[j]], [0])), shape=(dim_b, 1))
            else:  # a bound dropped: dy_j back, its own row
                c = bs.csc[:, [j]].tocoo()
                b_q[i] = b[j] - float(c.data @ x_fixed[c.row])  # (K is symmetric)
                for rr, vv in zip(c.row.tolist(), c.data.tolist(), strict=True):
                    if rr in free:
                        f[i, free[rr]] += vv
                if col is None:
                    in_p = bs.keep[c.row]
                    col = sp.csc_matrix((c.data[in_p], (bs.new[c.row[in_p]],
                                                        np.zeros(in_p.sum(), int))),
                                        shape=(dim_b, 1))
            if cached is None:  # the column and its solve with the base's factors, kept
                bs.cache[key] = (col, bs.lu.solve(col.toarray().ravel()))
            e_cols.append(col)
        if k:
            e = sp.hstack(e_cols, format="csc")
            zm = np.column_stack([bs.cache[key][1] for key in keys])
            t = bs.lu.solve(b_p)
            schur = f - (e.T @ zm)
            try:
                x_q = np.linalg.solve(schur, b_q - e.T @ t)
            except np.linalg.LinAlgError:
                return None
            x_p = t - zm @ x_q
        else:
            x_p, x_q = bs.lu.solve(b_p), np.zeros(0)
        # Back to the layout of the unknowns before elimination.
        x = np.zeros(base + g.size)
        full = np.zeros(bs.keep.size)
        full[bs.keep] = x_p
        x[:base] = full[:base]
        x[base + np.flatnonzero(held)] = full[held_at]
        x[add_at] = x_q[: g_add.size]
        x[fix_del] = x_q[k - fix_del.size :]
        x[fix] = fix_val
        # The backward error of the working set's own system (its unfixed rows).
        rows, cols, vals = coo
        res = np.bincount(rows, vals * x[cols], minlength=x.size) - b
        res[fix] = 0.0
        scale = float(np.max(np.abs(vals))) * float(np.max(np.abs(x))) + float(np.max(np.abs(b)))
        if not np.all(np.isfinite(x)) or float(np.max(np.abs(res))) > self.SCHUR_TOL * scale:
            return None
        return x
