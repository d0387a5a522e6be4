"""SE(2) pose-graph optimisation — sparse Levenberg–Marquardt, robust kernel.

Nodes are poses; an edge (i, j, z, Ω) says "j seen from i is z" with information Ω.  The error
of an edge is e = t2v(z⁻¹ ⊕ (x_i⁻¹ ⊕ x_j)) (g2o's SE2 edge); Jacobians are analytic, the
normal equations are assembled with scipy.sparse and solved by SuperLU.  Edges flagged robust
(loop closures) are down-weighted by a Cauchy kernel, so one bad closure bends the graph a
little instead of tearing it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import sparse
from scipy.sparse.linalg import splu

from controller.localization.se2 import wrap

F64 = npt.NDArray[np.float64]


def _solve(H: sparse.csc_matrix, b: F64) -> F64:
    # The normal equations are symmetric: a minimum-degree ordering on H's own pattern keeps
    # the factor sparse (COLAMD, the default, orders for general matrices and fills in badly).
    lu = splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    return np.asarray(lu.solve(b), dtype=np.float64)


class PoseGraph:
    """A growing pose graph; node 0 is held fixed (the gauge)."""

    def __init__(self, robust_scale: float = 3.0) -> None:
        if not robust_scale > 0:
            raise ValueError(f"robust_scale must be > 0, got {robust_scale!r}")
        self.robust_scale = float(robust_scale)
        self._buf = np.zeros((64, 3))
        self._n = 0
        self._i: list[int] = []
        self._j: list[int] = []
        self._z: list[F64] = []
        self._info: list[F64] = []
        self._robust: list[bool] = []

    @property
    def poses(self) -> F64:
        """Current estimates, (n, 3) — a view: copy before keeping it across optimize()."""
        return self._buf[: self._n]

    def __len__(self) -> int:
        return self._n

    @property
    def num_edges(self) -> int:
        return len(self._i)

    def add_node(self, pose: npt.ArrayLike) -> int:
        if self._n == self._buf.shape[0]:
            self._buf = np.concatenate((self._buf, np.zeros_like(self._buf)))
        self._buf[self._n] = np.asarray(pose, dtype=np.float64).reshape(3)
        self._n += 1
        return self._n - 1

    def set_poses(self, poses: F64) -> None:
        if poses.shape != (self._n, 3):
            raise ValueError(f"poses must have shape ({self._n}, 3), got {poses.shape}")
        self._buf[: self._n] = poses

    def add_edge(
        self, i: int, j: int, z: npt.ArrayLike, info: npt.ArrayLike, robust: bool = False
    ) -> None:
        n = self._n
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ValueError(f"edge nodes must be distinct in [0, {n}), got {i}, {j}")
        omega = np.asarray(info, dtype=np.float64).reshape(3, 3)
        self._i.append(i)
        self._j.append(j)
        self._z.append(np.asarray(z, dtype=np.float64).reshape(3))
        self._info.append(omega)
        self._robust.append(robust)

    def _errors(self, x: F64) -> tuple[F64, F64, F64]:
        ii = np.asarray(self._i)
        jj = np.asarray(self._j)
        Z = np.asarray(self._z)
        xi, xj = x[ii], x[jj]
        ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
        cz, sz = np.cos(Z[:, 2]), np.sin(Z[:, 2])
        dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
        # t_ij = R_i^T (t_j - t_i); e_t = R_z^T (t_ij - t_z)
        tx = ci * dx + si * dy - Z[:, 0]
        ty = -si * dx + ci * dy - Z[:, 1]
        e = np.column_stack(
            (cz * tx + sz * ty, -sz * tx + cz * ty, wrap(xj[:, 2] - xi[:, 2] - Z[:, 2]))
        )
        # A = de/dx_i, B = de/dx_j (3×3 per edge)
        m = ii.size
        A = np.zeros((m, 3, 3))
        B = np.zeros((m, 3, 3))
        # R_z^T R_i^T
        r00 = cz * ci + sz * -si
        r01 = cz * si + sz * ci
        r10 = -sz * ci + cz * -si
        r11 = -sz * si + cz * ci
        # d(R_i^T (t_j - t_i))/dθ_i = [-s dx + c dy, -c dx - s dy]
        gx = -si * dx + ci * dy
        gy = -ci * dx - si * dy
        A[:, 0, 0], A[:, 0, 1] = -r00, -r01
        A[:, 1, 0], A[:, 1, 1] = -r10, -r11
        A[:, 0, 2] = cz * gx + sz * gy
        A[:, 1, 2] = -sz * gx + cz * gy
        A[:, 2, 2] = -1.0
        B[:, 0, 0], B[:, 0, 1] = r00, r01
        B[:, 1, 0], B[:, 1, 1] = r10, r11
        B[:, 2, 2] = 1.0
        return e, A, B

    def _weights(self, e: F64, omega: F64, scale: float | None = None) -> tuple[F64, F64]:
        chi2 = np.einsum("ni,nij,nj->n", e, omega, e)
        w = np.ones_like(chi2)
        rob = np.asarray(self._robust, dtype=bool)
        c2 = (scale or self.robust_scale) ** 2
        # Cauchy: ρ(s) = c² log(1 + s/c²); IRLS weight ρ'(s) = 1 / (1 + s/c²).
        w[rob] = 1.0 / (1.0 + chi2[rob] / c2)
        cost = np.where(rob, c2 * np.log1p(chi2 / c2), chi2)
        return w, cost

    def cost(self) -> float:
        if not self._i:
            return 0.0
        e, _, _ = self._errors(self.poses)
        return float(np.sum(self._weights(e, np.asarray(self._info))[1]))

    def optimize(
        self, iterations: int = 10, tolerance: float = 1e-6, robust_scale: float | None = None
    ) -> float:
        """Levenberg–Marquardt from the current poses; returns the final (robust) cost.
        ``robust_scale`` overrides the Cauchy kernel's scale for this run (see
        :meth:`optimize_graduated`)."""
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if robust_scale is not None and not robust_scale > 0:
            raise ValueError(f"robust_scale must be > 0, got {robust_scale!r}")
        x = self.poses.copy()
        n = x.shape[0]
        if n < 2 or not self._i:
            return 0.0
        omega = np.asarray(self._info)
        ii = np.asarray(self._i)
        jj = np.asarray(self._j)
        e, A, B = self._errors(x)
        w, cost_v = self._weights(e, omega, robust_scale)
        cost = float(cost_v.sum())
        lam = 1e-4
        base = np.arange(3)
        rows_blk = np.repeat(base, 3)
        cols_blk = np.tile(base, 3)
        for _ in range(iterations):
            Wo = omega * w[:, None, None]
            AtW = np.einsum("nki,nkj->nij", A, Wo)
            BtW = np.einsum("nki,nkj->nij", B, Wo)
            Hii = np.einsum("nik,nkj->nij", AtW, A)
            Hij = np.einsum("nik,nkj->nij", AtW, B)
            Hjj = np.einsum("nik,nkj->nij", BtW, B)
            bi = np.einsum("nij,nj->ni", AtW, e)
            bj = np.einsum("nij,nj->ni", BtW, e)
            ri = (3 * ii)[:, None] + rows_blk[None, :]
            ci = (3 * ii)[:, None] + cols_blk[None, :]
            rj = (3 * jj)[:, None] + rows_blk[None, :]
            cj = (3 * jj)[:, None] + cols_blk[None, :]
            rows = np.concatenate([ri, ri, rj, rj], axis=None)
            cols = np.concatenate([ci, cj, ci, cj], axis=None)
            vals = np.concatenate(
                [
                    Hii.reshape(-1, 9),
                    Hij.reshape(-1, 9),
                    Hij.transpose(0, 2, 1).reshape(-1, 9),
                    Hjj.reshape(-1, 9),
                ],
                axis=None,
            )
            H = sparse.coo_matrix((vals, (rows, cols)), shape=(3 * n, 3 * n)).tocsc()
            b = np.zeros(3 * n)
            np.add.at(b, (3 * ii)[:, None] + base, bi)
            np.add.at(b, (3 * jj)[:, None] + base, bj)
            diag = H.diagonal()
            # Gauge: node 0 fixed by a stiff prior on its block.
            fix = np.zeros(3 * n)
            fix[:3] = 1e12
            improved = False
            for _attempt in range(6):
                Hd = H + sparse.diags(lam * np.maximum(diag, 1e-9) + fix + 1e-12)
                dx = -_solve(Hd.tocsc(), b)
                x_new = x + dx.reshape(n, 3)
                x_new[:, 2] = wrap(x_new[:, 2])
                e_new, A_new, B_new = self._errors(x_new)
                w_new, cost_new_v = self._weights(e_new, omega, robust_scale)
                cost_new = float(cost_new_v.sum())
                if cost_new < cost:
                    improved = True
                    rel = (cost - cost_new) / max(cost, 1e-12)
                    x, e, A, B, w, cost = x_new, e_new, A_new, B_new, w_new, cost_new
                    lam = max(lam / 3.0, 1e-9)
                    break
                lam *= 10.0
            if not improved or rel < tolerance:
                break
        self.set_poses(x)
        return cost

    def optimize_graduated(self, start_scale: float, iterations: int = 5) -> float:
        """Graduated non-convexity for a large verified correction: the Cauchy kernel starts
        ``start_scale`` wide and narrows by 10× per stage down to its own scale.

        A closure that says the map is 30 m off has a χ² of ~10⁵ against its 5 cm std: the
        kernel at its working scale (3) gives it a weight of ~10⁻⁴, so one optimisation
        barely moves the map towards it, and the next closure search still looks 30 m off
        the truth.  Wide first, every closure pulls as in least squares and the map moves;
        as the kernel narrows, closures that then disagree with the rest lose their weight.
        """
        if not start_scale > 0:
            raise ValueError(f"start_scale must be > 0, got {start_scale!r}")
        scale = max(float(start_scale), self.robust_scale)
        while scale > self.robust_scale:
            self.optimize(iterations, robust_scale=scale)
            scale /= 10.0
        return self.optimize(iterations)
