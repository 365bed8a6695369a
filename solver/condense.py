"""The coordination QP in the coupling space: each area condenses its own block.

The coordination QP (``AladinSolver._coordinate``) is separable but for its consensus rows:

    min sum_i 1/2 dy_i' H_i dy_i + g_i' dy_i + lam' s + mu/2 |s|^2
    s.t. C_i dy_i = r_i  (each area's equality rows and working set)
         sum_i A_i (y_i + dy_i) = s

An area alone may be singular (an area without the reference bus can turn all its angles),
so it factors K^_i = [H_i + A_i' D A_i, C_i'; C_i, -eps I] instead of its own KKT block K_i
and sends only S_i = B_i' K^_i^-1 B_i (B_i = [A_i'; 0]), A_i y_i and A_i u_i, with u_i the
block's step at zero consensus multipliers: m_i x m_i numbers for its m_i consensus rows.
With nu_i = D A_i dy_i, which takes D out again exactly, the QP's consensus multipliers
solve one sparse symmetric system of size sum_i m_i + n_cons (:func:`solve_coupled`), and
each area's step is dx_i = K^_i^-1 (r_i - B_i (E_i' lam_qp - nu_i)).

The limits (inequality rows and bounds) are handled either by a primal-dual interior-point
method whose Newton steps are condensed the same way (:class:`AreaQp`, the ``interior``
coordinator), or by a working set (:class:`AreaBlock`): held exactly, with primal-dual
active-set rounds (add the violated rows, drop the wrong-sign ones), each area checking
its own rows after every coupled solve (the ``condensed`` coordinator, and the polishing
round of the interior point's solution).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

CONS_REG = 1.0  # D (scaled cost units: the order of the Hessians' entries)
EPS_C = 1e-12  # -eps I on the rows: degenerate working sets stay solvable
PROX = 1e-6  # proximal term on the areas' Hessians (scaled cost units per (p.u.)^2)
DENSE_FLIP = 2000  # flip takes a Hessian of up to this order as one dense array


def flip(h: sp.spmatrix, floor: float) -> sp.csc_matrix:
    """Eigenvalues of a symmetric matrix mirrored and floored: a positive definite copy.

    Done per block of the matrix's sparsity graph (the intervals of the horizon and the
    decoupled variables are separate blocks): exact, and cheaper than one decomposition.
    A flipped block is dense; :func:`flip_split` gives it as sparse plus low rank."""
    s, u = flip_split(h, floor)
    return sp.csc_matrix(s + u @ u.T)


LIFT_SHARE = 1 / 3  # a block is split while its correction's rank is at most this share
# A block of more variables than this is made diagonally dominant (:func:`dominant`'s rows)
# instead of flipped: its eigendecomposition and its dense (or wide low-rank) flip cost
# what the rest of the QP does not. case1354pegase's random partition seed 1 (3 areas,
# one of 988 buses and 3,308 variables) spent 2 minutes in each flipped coordination QP
# against 10 s in the others; made dominant, its run took 22 iterations and 61 s. The
# graph areas' blocks of case2869pegase (16 areas) have at most 524 variables, the
# 1,000-bus feeder's (10 areas) 214.
FLIP_MAX_ORDER = 1000


def flip_split(h: sp.spmatrix, floor: float) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """:func:`flip` as a sparse part and a low-rank part, ``flip(h) = s + u u'``.

    A block whose eigenvalues are mostly of one sign is flipped by a correction of low
    rank: with h = V diag(w) V' and the floored magnitudes f = max(|w|, floor),
    V diag(f) V' = h + V diag(f - w) V' (nonzero where w < floor)
                 = -h + V diag(f + w) V' (nonzero where w > -floor),
    so s takes the block's own entries (or their negatives) and u the few columns
    V sqrt(f -+ w), whichever side is smaller. On the 1,000-bus feeder 90 % of a block's
    eigenvalues are negative: its 214 x 214 flipped block is -h plus a rank-30 term, and
    a KKT matrix that carries u in extra columns (``solver.aladin._Kkt``) stays sparse.
    A block whose correction has more than ``LIFT_SHARE`` of its order is flipped dense
    into s, as :func:`flip` does; one of more than ``FLIP_MAX_ORDER`` variables is not
    flipped but takes :func:`dominant`'s rows (sparse, positive definite)."""
    h = sp.csr_matrix((h + h.T) / 2)
    n = h.shape[0]
    n_blocks, label = connected_components(h != 0, directed=False)
    size = np.bincount(label, minlength=n_blocks)
    rows, cols, vals = [], [], []
    u_rows, u_cols, u_vals, rank = [], [], [], 0
    single = np.flatnonzero(size[label] == 1)
    diag = h.diagonal()
    rows.append(single)
    cols.append(single)
    vals.append(np.maximum(np.abs(diag[single]), floor))
    # Small matrices whole as dense (one conversion instead of one slice per block), and
    # the blocks of one size decomposed together (the horizon's intervals are alike).
    dense = h.toarray() if n <= DENSE_FLIP else None
    multi = np.flatnonzero(size > 1)
    big = multi[size[multi] > FLIP_MAX_ORDER]
    if big.size:
        d = dominant(h, floor).tocoo()
        keep = np.isin(label[d.row], big)
        rows.append(d.row[keep])
        cols.append(d.col[keep])
        vals.append(d.data[keep])
        multi = multi[size[multi] <= FLIP_MAX_ORDER]
    members = np.argsort(label, kind="stable")
    first = np.r_[0, np.cumsum(size)]
    for k in np.unique(size[multi]):
        blocks = multi[size[multi] == k]
        idx = np.stack([members[first[b] : first[b] + k] for b in blocks])  # (blocks, k)
        sub = (dense[idx[:, :, None], idx[:, None, :]] if dense is not None
               else np.stack([h[i][:, i].toarray() for i in idx]))
        w, v = np.linalg.eigh(sub)
        f = np.maximum(np.abs(w), floor)
        for j, i in enumerate(idx):
            up, down = w[j] < floor, w[j] > -floor  # the two sides' correction columns
            side, sign = (up, 1.0) if up.sum() <= down.sum() else (down, -1.0)
            r = int(side.sum())
            if r > LIFT_SHARE * k:
                mat = (v[j] * f[j]) @ v[j].T
            else:
                mat = sign * sub[j]
                col = v[j][:, side] * np.sqrt(f[j][side] - sign * w[j][side])
                u_rows.append(np.repeat(i, r))
                u_cols.append(np.tile(rank + np.arange(r), k))
                u_vals.append(col.ravel())
                rank += r
            nz = mat != 0
            rows.append(np.broadcast_to(i[:, None], (k, k))[nz])
            cols.append(np.broadcast_to(i[None, :], (k, k))[nz])
            vals.append(mat[nz])
    s = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    if not u_vals:
        return s, sp.csc_matrix((n, 0))
    u = sp.csc_matrix((np.concatenate(u_vals), (np.concatenate(u_rows), np.concatenate(u_cols))),
                      shape=(n, rank))
    return s, u


def shift(h: sp.spmatrix, floor: float) -> sp.csc_matrix:
    """A positive definite copy that keeps the sparsity: each block of the matrix's
    sparsity graph shifted by (floor - its smallest eigenvalue) I where that is below
    ``floor``. Coarser than :func:`flip` (every direction of a block moves), but a
    flipped block is dense, and its fill made the areas' factorizations 10x slower."""
    h = sp.csr_matrix((h + h.T) / 2)
    n_blocks, label = connected_components(h != 0, directed=False)
    size = np.bincount(label, minlength=n_blocks)
    add = np.zeros(h.shape[0])
    diag = h.diagonal()
    single = size[label] == 1
    add[single] = np.maximum(floor - diag[single], 0.0)
    for b in np.flatnonzero(size > 1):
        idx = np.flatnonzero(label == b)
        w_min = sla.eigvalsh(h[idx][:, idx].toarray(), subset_by_index=(0, 0))[0]
        if w_min < floor:
            add[idx] = floor - w_min
    return sp.csc_matrix(h + sp.diags(add))


def dominant(h: sp.spmatrix, floor: float) -> sp.csc_matrix:
    """A positive definite copy that keeps the sparsity and moves each row only as far as
    it needs: the diagonal raised to ``floor`` + the row's off-diagonal absolute sum where
    it is below that (Gershgorin: strictly diagonally dominant, so positive definite). A
    row coupled to nothing indefinite keeps its entries; :func:`shift` moves a whole block."""
    h = sp.csr_matrix((h + h.T) / 2)
    diag = h.diagonal()
    off = np.asarray(abs(h).sum(axis=1)).ravel() - np.abs(diag)
    return sp.csc_matrix(h + sp.diags(np.maximum(floor + off - diag, 0.0)))


CONVEXIFIERS = {"flip": flip, "shift": shift, "dominant": dominant}


def check_convexify(how: str) -> None:
    """ValueError unless ``how`` names one of :data:`CONVEXIFIERS`."""
    if how not in CONVEXIFIERS:
        *rest, last = (repr(name) for name in CONVEXIFIERS)
        raise ValueError(f"convexify {how!r}: {', '.join(rest)} or {last}")


def convexified(h: sp.spmatrix, how: str | None, floor: float) -> sp.spmatrix:
    """h made positive definite by ``how`` ("flip", "shift", "dominant") or, with None, h
    itself."""
    if how is None:
        return h
    check_convexify(how)
    return CONVEXIFIERS[how](h, floor)


class _Limits:
    """An area's rows of the coordination QP at its local solution: its equality rows
    (``j_eq`` dy = ``r_eq``) and its limits ``m_lo`` <= M dy <= ``m_hi``, M = [J_ineq; I]
    (the linearized inequality rows and the variable bounds, as offsets from y), with the
    proximal term on H and D on the consensus variables that both condensed paths use."""

    def __init__(
        self, h: sp.spmatrix, jac: sp.spmatrix, g: np.ndarray, y: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], cons_col: np.ndarray,
    ) -> None:
        lbx, ubx, lbg, ubg = bounds
        n = y.size
        jac = sp.csr_matrix(jac)
        self.n, self.n_g = n, g.size
        self.eq = np.flatnonzero(lbg == ubg)
        self.ineq = np.flatnonzero(lbg != ubg)
        # A small proximal term: a direction that only the coupled problem fixes (no
        # curvature, no row of the area's but the consensus) would make the area's block
        # singular and its Schur complement 1e17 (synthetic:60:3 at T = 1).
        self.h = sp.csc_matrix(h) + PROX * sp.identity(n, format="csc")
        self.j_eq = jac[self.eq]
        self.r_eq = lbg[self.eq] - g[self.eq]
        self.m_rows = sp.vstack([jac[self.ineq], sp.identity(n, format="csr")], format="csr")
        self.m_lo = np.r_[lbg[self.ineq] - g[self.ineq], lbx - y]
        self.m_hi = np.r_[ubg[self.ineq] - g[self.ineq], ubx - y]
        self.fixed = self.m_lo == self.m_hi
        # D on the consensus variables (a variable in several rows gets each row's D).
        self.d_diag = sp.diags(np.bincount(cons_col, np.full(cons_col.size, CONS_REG), n))


class AreaBlock:
    """One area's block of the coordination QP at its local solution, and its working set.

    Limits: the rows of M = [J_ineq; I] between m_lo and m_hi (the linearized inequality
    rows and the variable bounds, as offsets from the local solution)."""

    def __init__(
        self, h: sp.spmatrix, jac: sp.spmatrix, grad: np.ndarray, g: np.ndarray, y: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        cons_col: np.ndarray, cons_sign: np.ndarray,
        work: tuple[np.ndarray, np.ndarray] | None, active_tol: float,
    ) -> None:
        rows = _Limits(h, jac, g, y, bounds, cons_col)
        self.n, self.n_g, self.eq, self.ineq = rows.n, rows.n_g, rows.eq, rows.ineq
        self.h, self.j_eq, self.r_eq, self.d_diag = rows.h, rows.j_eq, rows.r_eq, rows.d_diag
        self.m_rows, self.m_lo, self.m_hi = rows.m_rows, rows.m_lo, rows.m_hi
        self.fixed = rows.fixed
        self.grad = grad
        self.y = y
        self.cols, self.sign = cons_col, cons_sign
        if work is None or work[0].size != self.m_lo.size:
            lo = self.fixed | (self.m_lo >= -active_tol)
            work = (lo, ~lo & (self.m_hi <= active_tol))
        self.work_lo = work[0] | self.fixed
        self.work_hi = work[1] & ~self.work_lo
        self._lu: _Refined | None = None
        self._act = np.zeros(0, dtype=int)
        self._r = np.zeros(0)

    def condense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Factor K^ for the working set; returns (S, A y, A u) on the area's rows."""
        act = np.flatnonzero(self.work_lo | self.work_hi)
        c = sp.vstack([self.j_eq, self.m_rows[act]], format="csc")
        r = np.r_[self.r_eq, np.where(self.work_lo[act], self.m_lo[act], self.m_hi[act])]
        na = c.shape[0]
        kkt = sp.bmat([[self.h + self.d_diag, c.T], [c, -EPS_C * sp.identity(na)]], format="csc")
        self._lu = _Refined(kkt)
        self._act, self._r = act, r
        n, cols = self.n, self.cols
        rhs = np.zeros((n + na, cols.size + 1))
        rhs[:n, 0] = -self.grad
        rhs[n:, 0] = r
        rhs[cols, 1 + np.arange(cols.size)] = self.sign
        sol = self._lu.solve(rhs)
        schur = self.sign[:, None] * sol[cols, 1:]
        return (schur + schur.T) / 2, self.sign * self.y[cols], self.sign * sol[cols, 0]

    def expand(self, eff: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The step for eff = E' lam_qp - nu: (dy, kappa of g, settled). Not settled: the
        working set is updated (violated rows added, wrong-sign rows dropped) for the next
        round."""
        n = self.n
        rhs = np.r_[-self.grad, self._r]
        np.add.at(rhs, self.cols, -self.sign * eff)
        sol = self._lu.solve(rhs)
        dy = sol[:n]
        n_eq = self.eq.size
        k_act = sol[n + n_eq :]
        kappa = np.zeros(self.n_g)
        kappa[self.eq] = sol[n : n + n_eq]
        in_g = self._act < self.ineq.size
        kappa[self.ineq[self._act[in_g]]] = k_act[in_g]
        # The KKT conditions of the area's rows: feasible, multipliers of the right sign
        # (with the Lagrangian f + kappa' c: kappa <= 0 at a lower limit, >= 0 at an upper).
        v = self.m_rows @ dy
        free = ~(self.work_lo | self.work_hi)
        add_lo = free & (v < self.m_lo - 1e-10)
        add_hi = free & (v > self.m_hi + 1e-10)
        k_m = np.zeros(self.m_lo.size)
        k_m[self._act] = k_act
        wrong = np.where(self.work_lo & ~self.fixed, k_m, 0.0) - np.where(self.work_hi, k_m, 0.0)
        drop = wrong > 1e-12
        settled = not (add_lo.any() or add_hi.any() or drop.any())
        if not settled:
            self.work_lo = (self.work_lo & ~drop) | add_lo
            self.work_hi = (self.work_hi & ~drop) | add_hi
        return dy, kappa, settled

    @property
    def work(self) -> tuple[np.ndarray, np.ndarray]:
        return self.work_lo.copy(), self.work_hi.copy()


def solve_coupled(
    blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], rows_of: list[np.ndarray],
    lam: np.ndarray, mu: np.ndarray | float,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The consensus multipliers from the areas' condensed blocks (S_i, A_i y_i, A_i u_i):

        [S_i - D^-1   -S_i E_i'          ] [nu    ]   [-A_i u_i                        ]
        [-E_i S_i      sum E S E' + I/mu ] [lam_qp] = [sum E A (y + u) + lam / mu       ]

    Returns lam_qp and, per area, eff_i = E_i' lam_qp - nu_i for its step."""
    n = lam.size
    off = np.cumsum([0] + [r.size for r in rows_of])
    nn = int(off[-1])
    rows, cols, vals = [], [], []
    rhs = np.zeros(nn + n)
    rhs[nn:] = lam / mu
    for i, (r, (s, ay, au)) in enumerate(zip(rows_of, blocks, strict=True)):
        m = r.size
        loc = off[i] + np.arange(m)
        glob = nn + r
        rows += [np.repeat(loc, m), loc, np.repeat(loc, m), np.repeat(glob, m),
                 np.repeat(glob, m)]
        cols += [np.tile(loc, m), loc, np.tile(glob, m), np.tile(loc, m), np.tile(glob, m)]
        vals += [s.ravel(), np.full(m, -1.0 / CONS_REG), -s.ravel(), -s.T.ravel(), s.ravel()]
        rhs[loc] = -au
        rhs[glob] += ay + au
    rows.append(nn + np.arange(n))
    cols.append(nn + np.arange(n))
    vals.append(np.full(n, 1.0 / mu))
    mat = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nn + n, nn + n)
    )
    sol = _Refined(mat).solve(rhs)
    nu, lam_qp = sol[:nn], sol[nn:]
    return lam_qp, [lam_qp[r] - nu[off[i] : off[i + 1]] for i, r in enumerate(rows_of)]


class _Refined:
    """A sparse LU and solves refined against the matrix (iterative refinement: the
    Newton blocks carry z / t from 1e-12 to 1e12). The Schur complements are refined too
    (``steps`` times, one right-hand side per consensus column): on case300's 2-area
    partition at T = 5 that is most of the interior-point coordinator's time."""

    steps = 2

    def __init__(self, m: sp.csc_matrix) -> None:
        self.m = m
        self.lu = _factor(m)

    def solve(self, rhs: np.ndarray, steps: int | None = None) -> np.ndarray:
        x = self.lu.solve(rhs)
        for _ in range(self.steps if steps is None else steps):
            x = x + self.lu.solve(rhs - self.m @ x)
        return x


def _factor(m: sp.csc_matrix, permc_spec: str = "COLAMD") -> spla.SuperLU:
    """Sparse LU; a singular matrix gets delta I on its first block tried (rarely needed)."""
    try:
        lu = spla.splu(m, permc_spec=permc_spec)
        if np.all(np.isfinite(lu.U.diagonal())) and np.all(lu.U.diagonal() != 0):
            return lu
    except RuntimeError:
        pass
    if not np.all(np.isfinite(m.data)):
        raise np.linalg.LinAlgError("the matrix has entries that are not finite")
    for delta in (1e-10, 1e-6):
        try:
            return spla.splu(m + delta * sp.identity(m.shape[0], format="csc"),
                             permc_spec=permc_spec)
        except RuntimeError:
            continue
    raise np.linalg.LinAlgError("the matrix is singular")


class AreaQp:
    """One area's block of the coordination QP, solved by a primal-dual interior-point
    method together with the other areas (``AladinSolver._coordinate_interior``).

    Each limit row r of M (lower and upper sides where finite) gets a slack t > 0 and a
    multiplier z > 0; every Newton step reduces to the area's block with
    H + M' Sigma M (Sigma = z / t per side), condensed onto the consensus rows like any
    other: no working set, a fixed path of factorizations. Rows with equal limits are
    equality rows. Multipliers follow the Lagrangian f + kappa' c (a row's is z_u - z_l)."""

    fraction = 0.995  # fraction to the boundary of t and z
    start_floor = 1e-3

    def __init__(
        self, h: sp.spmatrix, jac: sp.spmatrix, grad: np.ndarray, g: np.ndarray, y: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        cons_col: np.ndarray, cons_sign: np.ndarray,
        lam_g: np.ndarray | None = None, lam_x: np.ndarray | None = None,
    ) -> None:
        """``lam_g``, ``lam_x``: the local solution's multipliers, the start of the rows'
        (their sign as in the Lagrangian f + lam' c)."""
        rows = _Limits(h, jac, g, y, bounds, cons_col)
        n, eq, ineq = rows.n, rows.eq, rows.ineq
        m_rows, m_lo, m_hi, fixed = rows.m_rows, rows.m_lo, rows.m_hi, rows.fixed
        lim = np.flatnonzero(~fixed & (np.isfinite(m_lo) | np.isfinite(m_hi)))
        self.n, self.n_g, self.eq, self.ineq = n, rows.n_g, eq, ineq
        self.h, self.d_diag = rows.h, rows.d_diag
        self.grad, self.y = grad, y
        # Equality rows: the area's own and the rows held at equal limits.
        self.c = sp.vstack([rows.j_eq, m_rows[np.flatnonzero(fixed)]], format="csr")
        self.r = np.r_[rows.r_eq, m_lo[fixed]]
        self.fixed_rows = np.flatnonzero(fixed)
        self.m = m_rows[lim]
        self.lim = lim
        self.lo, self.hi = m_lo[lim], m_hi[lim]
        self.has_lo, self.has_hi = np.isfinite(self.lo), np.isfinite(self.hi)
        self.cols, self.sign = cons_col, cons_sign
        # Start: dy = 0, the slacks at the local solution's distances to the limits and
        # the multipliers the local solution's, both kept off zero by ``start_floor``.
        lam_g = np.zeros(g.size) if lam_g is None else lam_g
        lam_x = np.zeros(n) if lam_x is None else lam_x
        mult = np.r_[lam_g[ineq], lam_x][lim]
        f0 = self.start_floor
        self.dy = np.zeros(n)
        self.kappa = np.r_[lam_g[eq], np.zeros(self.fixed_rows.size)]
        self.t_lo = np.where(self.has_lo, np.maximum(-self.lo, f0), 1.0)
        self.t_hi = np.where(self.has_hi, np.maximum(self.hi, f0), 1.0)
        self.z_lo = np.where(self.has_lo, np.maximum(-mult, f0), 0.0)
        self.z_hi = np.where(self.has_hi, np.maximum(mult, f0), 0.0)
        self._step: tuple[np.ndarray, ...] | None = None
        self._lu: _Refined | None = None
        self._mt = sp.csr_matrix(self.m.T)

    # -- residuals ------------------------------------------------------------------
    def _residuals(self, lam_qp: np.ndarray) -> tuple[np.ndarray, ...]:
        """(r_d without the consensus term, r_eq, r_lo, r_hi); lam_qp enters r_d by A'."""
        md = self.m @ self.dy
        r_d = self.h @ self.dy + self.grad + self.c.T @ self.kappa + self.m.T @ (
            self.z_hi - self.z_lo)
        np.add.at(r_d, self.cols, self.sign * lam_qp)
        r_eq = self.c @ self.dy - self.r
        r_lo = np.where(self.has_lo, md - self.lo - self.t_lo, 0.0)
        r_hi = np.where(self.has_hi, self.hi - md - self.t_hi, 0.0)
        return r_d, r_eq, r_lo, r_hi

    def complementarity(self) -> tuple[float, int]:
        """Sum of t z over the finite sides, and their number."""
        s = float(self.t_lo[self.has_lo] @ self.z_lo[self.has_lo]
                  + self.t_hi[self.has_hi] @ self.z_hi[self.has_hi])
        return s, int(self.has_lo.sum() + self.has_hi.sum())

    def factor(self, lam_qp: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Factor the Newton block at the current iterate and condense it: (S,
        A (y + dy), the largest residual of the area's rows). The right-hand side follows
        from :meth:`rhs` (one factorization, a predictor and a corrector)."""
        r_d, r_eq, r_lo, r_hi = self._residuals(lam_qp)
        with np.errstate(divide="ignore", invalid="ignore"):
            sigma = (np.where(self.has_lo, self.z_lo / self.t_lo, 0.0)
                     + np.where(self.has_hi, self.z_hi / self.t_hi, 0.0))
        sigma = np.minimum(np.nan_to_num(sigma, nan=0.0, posinf=1e20), 1e20)
        h_hat = self.h + self._mt @ sp.diags(sigma) @ self.m
        nc = self.c.shape[0]
        kkt = sp.bmat([[h_hat + self.d_diag, self.c.T], [self.c, -EPS_C * sp.identity(nc)]],
                      format="csc")
        self._lu = _Refined(kkt)
        n, cols = self.n, self.cols
        unit = np.zeros((n + nc, cols.size))
        unit[cols, np.arange(cols.size)] = self.sign
        schur = self.sign[:, None] * self._lu.solve(unit)[cols]
        self._res = (r_d, r_eq, r_lo, r_hi)
        resid = max(float(np.max(np.abs(x), initial=0.0)) for x in self._res)
        ay = self.sign * (self.y[self.cols] + self.dy[self.cols])
        return (schur + schur.T) / 2, ay, resid

    def rhs(self, target: float, corrector: bool) -> np.ndarray:
        """Set the Newton right-hand side for complementarity ``target`` (a predictor: 0),
        with the predictor's second-order term if ``corrector`` (Mehrotra); returns A u,
        the step's consensus part at zero consensus multipliers."""
        r_d, r_eq, r_lo, r_hi = self._res
        w_lo = np.full(self.t_lo.size, target)
        w_hi = np.full(self.t_hi.size, target)
        if corrector:
            _, _, d_t_lo, d_t_hi, d_z_lo, d_z_hi = self._step
            w_lo = w_lo - d_t_lo * d_z_lo
            w_hi = w_hi - d_t_hi * d_z_hi
        with np.errstate(divide="ignore", invalid="ignore"):
            q_lo = np.where(self.has_lo, (w_lo - self.z_lo * r_lo) / self.t_lo - self.z_lo, 0)
            q_hi = np.where(self.has_hi, (w_hi - self.z_hi * r_hi) / self.t_hi - self.z_hi, 0)
        rhs = np.r_[-(r_d + self._mt @ (q_hi - q_lo)), -r_eq]
        self._rhs = (rhs, w_lo, w_hi)
        return self.sign * self._lu.solve(rhs)[self.cols]

    def direction(self, eff: np.ndarray) -> tuple[float, float, float, float]:
        """The Newton step for eff = E' dlam - nu; returns the largest step length <= 1
        keeping t and z positive (fraction to the boundary) and the coefficients
        (c0, c1, c2) of the complementarity sum after a step alpha, c0 + c1 a + c2 a^2."""
        rhs0, w_lo, w_hi = self._rhs
        r_d, r_eq, r_lo, r_hi = self._res
        rhs = rhs0.copy()
        np.add.at(rhs, self.cols, -self.sign * eff)
        sol = self._lu.solve(rhs)
        d_dy, d_kappa = sol[: self.n], sol[self.n :]
        md = self.m @ d_dy
        with np.errstate(divide="ignore", invalid="ignore"):
            d_t_lo = np.where(self.has_lo, r_lo + md, 0.0)
            d_t_hi = np.where(self.has_hi, r_hi - md, 0.0)
            d_z_lo = np.where(self.has_lo, (w_lo - self.t_lo * self.z_lo
                                            - self.z_lo * d_t_lo) / self.t_lo, 0.0)
            d_z_hi = np.where(self.has_hi, (w_hi - self.t_hi * self.z_hi
                                            - self.z_hi * d_t_hi) / self.t_hi, 0.0)
        self._step = (d_dy, d_kappa, d_t_lo, d_t_hi, d_z_lo, d_z_hi)
        alpha = 1.0
        for v, d in ((self.t_lo, d_t_lo), (self.t_hi, d_t_hi), (self.z_lo, d_z_lo),
                     (self.z_hi, d_z_hi)):
            neg = d < 0
            if neg.any():
                alpha = min(alpha, float(np.min(-self.fraction * v[neg] / d[neg])))
        lo, hi = self.has_lo, self.has_hi
        c0, _count = self.complementarity()
        c1 = float(d_t_lo[lo] @ self.z_lo[lo] + self.t_lo[lo] @ d_z_lo[lo]
                   + d_t_hi[hi] @ self.z_hi[hi] + self.t_hi[hi] @ d_z_hi[hi])
        c2 = float(d_t_lo[lo] @ d_z_lo[lo] + d_t_hi[hi] @ d_z_hi[hi])
        return alpha, c0, c1, c2

    def take(self, alpha: float) -> None:
        d_dy, d_kappa, d_t_lo, d_t_hi, d_z_lo, d_z_hi = self._step
        self.dy = self.dy + alpha * d_dy
        self.kappa = self.kappa + alpha * d_kappa
        self.t_lo = np.where(self.has_lo, self.t_lo + alpha * d_t_lo, 1.0)
        self.t_hi = np.where(self.has_hi, self.t_hi + alpha * d_t_hi, 1.0)
        self.z_lo = np.where(self.has_lo, self.z_lo + alpha * d_z_lo, 0.0)
        self.z_hi = np.where(self.has_hi, self.z_hi + alpha * d_z_hi, 0.0)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(dy, kappa of g): the QP's step and its multipliers of the area's rows."""
        kappa = np.zeros(self.n_g)
        n_eq = self.eq.size
        kappa[self.eq] = self.kappa[:n_eq]
        z = self.z_hi - self.z_lo
        in_g = self.lim < self.ineq.size
        kappa[self.ineq[self.lim[in_g]]] = z[in_g]
        fixed_g = self.fixed_rows < self.ineq.size
        kappa[self.ineq[self.fixed_rows[fixed_g]]] = self.kappa[n_eq:][fixed_g]
        return self.dy.copy(), kappa

    def working_set(self) -> tuple[np.ndarray, np.ndarray]:
        """The limits the interior point holds (slack below its multiplier), as (lower,
        upper) masks over all rows of M = [J_ineq; I]: the start of the polishing round."""
        n_m = self.ineq.size + self.n
        lo, hi = np.zeros(n_m, dtype=bool), np.zeros(n_m, dtype=bool)
        lo[self.lim] = self.has_lo & (self.t_lo < self.z_lo)
        hi[self.lim] = self.has_hi & (self.t_hi < self.z_hi) & ~lo[self.lim]
        return lo, hi
