"""A compiled (numba) twin of the quasi-static push, for CPU rollouts.

The torch implementation (:mod:`rtg.sim.problem`, :mod:`rtg.sim.newton`) is the reference and the
differentiable one; this module runs the *same* algorithm one batch element at a time in
machine code, in parallel over the batch: the same Ψ terms (damping, bounded pusher force, clamped
IPC barrier on exact vertex-to-polygon distances, lagged mollified friction, hinges), the same
constant-velocity predictor made feasible by halving, the same exact-Hessian Newton step with its
abs-eigenvalue fallback, trust region, the hinges' second-order correction of each trial step,
Armijo backtracking with the vertex-inside and separating-axis feasibility tests, and the same
convergence test. Results agree with the torch path to round-off (``tests/sim/test_fast_push.py``).
Used by :func:`rtg.sim.push` for quasi-static simulators on the CPU with the ``"ipc"`` barrier and
``hessian="exact"``.
"""

from __future__ import annotations

import math
import weakref
from typing import NamedTuple

import numba as nb
import numpy as np

__all__ = ["CompiledModel", "compiled_model", "drive_pusher_compiled"]

_JIT = dict(cache=True)
_MODELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # simulator -> (model, params)


@nb.njit(**_JIT)
def _barrier(s, s_hat):
    if s >= s_hat:
        return 0.0, 0.0, 0.0
    r = s / s_hat
    log_r = math.log(r)
    ds = s_hat - s
    return -ds * ds * log_r, ds * (2 * log_r + 1 - 1 / r), (1 / r) * (1 / r + 2) - 2 * log_r - 3


@nb.njit(**_JIT)
def _mollifier(y, eps):
    if y < eps:
        return -y**3 / (3 * eps**2) + y**2 / eps + eps / 3, y / eps * (2 - y / eps), 2 / eps * (1 - y / eps)
    return y, 1.0, 0.0


@nb.njit(**_JIT)
def _closest(qx, qy, verts, nv):
    """Closest point of polygon ``verts[:nv]`` (CCW, its frame) to q: diff, s, on_edge, normal, inside."""
    best = np.inf
    bdx = bdy = bnx = bny = 0.0
    bt = 0.0
    inside = True
    for k in range(nv):
        ax, ay = verts[k, 0], verts[k, 1]
        k1 = k + 1 if k + 1 < nv else 0
        ex, ey = verts[k1, 0] - ax, verts[k1, 1] - ay
        l2 = ex * ex + ey * ey
        rx, ry = qx - ax, qy - ay
        t = (rx * ex + ry * ey) / l2
        t = min(max(t, 0.0), 1.0)
        dx, dy = rx - t * ex, ry - t * ey
        s = dx * dx + dy * dy
        ln = math.sqrt(l2)
        nx, ny = ey / ln, -ex / ln
        if rx * nx + ry * ny >= 0:
            inside = False
        if s < best:
            best, bdx, bdy, bt, bnx, bny = s, dx, dy, t, nx, ny
    return bdx, bdy, best, (bt > 0) and (bt < 1), bnx, bny, inside


@nb.njit(**_JIT)
def _add_stencil(grad, hess, i, j, g6, h6, order):
    dofs = (3 * i, 3 * i + 1, 3 * i + 2, 3 * j, 3 * j + 1, 3 * j + 2)
    for a in range(6):
        grad[dofs[a]] += g6[a]
        if order >= 2:
            for b in range(6):
                hess[dofs[a], dofs[b]] += h6[a, b]


@nb.njit(**_JIT)
def _contact(p, i, j, vx, vy, verts, nverts, kappa, s_hat, grad, hess, order, g6, h6, jac):
    """Barrier of vertex (vx, vy) of body i against body j; returns its value (inf if inside)."""
    ti, tj = p[i, 2], p[j, 2]
    cij, sij = math.cos(ti - tj), math.sin(ti - tj)
    cj, sj = math.cos(tj), math.sin(tj)
    rvx, rvy = cij * vx - sij * vy, sij * vx + cij * vy
    dcx, dcy = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1]
    qx, qy = rvx + cj * dcx + sj * dcy, rvy - sj * dcx + cj * dcy
    dx, dy, s, on_edge, nx, ny, inside = _closest(qx, qy, verts[j], nverts[j])
    if inside:
        return np.inf
    if s >= s_hat:
        return 0.0
    b, b1, b2 = _barrier(s, s_hat)
    if order == 0:
        return kappa * b
    # Jacobian of q: [R_jᵀ, perp(rv), -R_jᵀ, -perp(q)]
    jac[0, 0], jac[0, 1], jac[1, 0], jac[1, 1] = cj, sj, -sj, cj
    jac[0, 2], jac[1, 2] = -rvy, rvx
    jac[0, 3], jac[0, 4], jac[1, 3], jac[1, 4] = -cj, -sj, sj, -cj
    jac[0, 5], jac[1, 5] = qy, -qx
    gx, gy = 2 * kappa * b1 * dx, 2 * kappa * b1 * dy
    for a in range(6):
        g6[a] = jac[0, a] * gx + jac[1, a] * gy
    if order >= 2:
        if on_edge:
            hs00, hs01, hs11 = 2 * nx * nx, 2 * nx * ny, 2 * ny * ny
        else:
            hs00, hs01, hs11 = 2.0, 0.0, 2.0
        h00 = kappa * (4 * b2 * dx * dx + b1 * hs00)
        h01 = kappa * (4 * b2 * dx * dy + b1 * hs01)
        h11 = kappa * (4 * b2 * dy * dy + b1 * hs11)
        for a in range(6):
            a0 = jac[0, a] * h00 + jac[1, a] * h01
            a1 = jac[0, a] * h01 + jac[1, a] * h11
            for c in range(6):
                h6[a, c] = a0 * jac[0, c] + a1 * jac[1, c]
        grv, gq = gx * rvx + gy * rvy, gx * qx + gy * qy
        h6[2, 2] += -grv
        h6[2, 5] += grv
        h6[5, 2] += grv
        h6[5, 5] += -gq
        gj0, gj1 = gx * sj + gy * cj, -gx * cj + gy * sj  # gᵀ J R_jᵀ
        h6[0, 5] += -gj0
        h6[1, 5] += -gj1
        h6[5, 0] += -gj0
        h6[5, 1] += -gj1
        h6[3, 5] += gj0
        h6[4, 5] += gj1
        h6[5, 3] += gj0
        h6[5, 4] += gj1
    _add_stencil(grad, hess, i, j, g6, h6, order)
    return kappa * b


@nb.njit(**_JIT)
def _offset_jacobian(p, i, ax, ay, j, bx, by, jr):
    """Writes ``∂r/∂(p_i, p_j)`` of r = X(a, p_i) - X(b, p_j) into ``jr (2, 6)`` (stencil order);
    returns the rotated anchors ``(R_i a, R_j b)`` as four numbers."""
    ci, si = math.cos(p[i, 2]), math.sin(p[i, 2])
    cj, sj = math.cos(p[j, 2]), math.sin(p[j, 2])
    rax, ray = ci * ax - si * ay, si * ax + ci * ay
    rbx, rby = cj * bx - sj * by, sj * bx + cj * by
    jr[:, :] = 0.0
    jr[0, 0], jr[1, 1], jr[0, 3], jr[1, 4] = 1.0, 1.0, -1.0, -1.0
    jr[0, 2], jr[1, 2] = -ray, rax
    jr[0, 5], jr[1, 5] = rby, -rbx
    return rax, ray, rbx, rby


@nb.njit(**_JIT)
def _two_point(p, i, ax, ay, j, bx, by, grad, hess, order, gr0, gr1, h00, h01, h11, g6, h6):
    """Chain rule for an energy of r = X(a, p_i) - X(b, p_j) with ∇_r = g_r and ∇²_r = H_r."""
    jr = np.empty((2, 6))
    rax, ray, rbx, rby = _offset_jacobian(p, i, ax, ay, j, bx, by, jr)
    for a in range(6):
        g6[a] = jr[0, a] * gr0 + jr[1, a] * gr1
    if order >= 2:
        for a in range(6):
            a0 = jr[0, a] * h00 + jr[1, a] * h01
            a1 = jr[0, a] * h01 + jr[1, a] * h11
            for c in range(6):
                h6[a, c] = a0 * jr[0, c] + a1 * jr[1, c]
        h6[2, 2] += -(gr0 * rax + gr1 * ray)
        h6[5, 5] += gr0 * rbx + gr1 * rby
    _add_stencil(grad, hess, i, j, g6, h6, order)


@nb.njit(**_JIT)
def _offset(p, i, ax, ay, j, bx, by):
    ci, si = math.cos(p[i, 2]), math.sin(p[i, 2])
    cj, sj = math.cos(p[j, 2]), math.sin(p[j, 2])
    return (ci * ax - si * ay + p[i, 0] - (cj * bx - sj * by + p[j, 0]),
            si * ax + ci * ay + p[i, 1] - (sj * bx + cj * by + p[j, 1]))


@nb.njit(**_JIT)
def _broad_phase(p, model, stencils):
    """Vertex stencils ``(a, b, vertex, pair)``: vertices of body a within d̂ of the bounding circle
    of body b, for the collision pairs whose circles are within d̂ (the torch contact set at margin
    0). Fills ``stencils`` and returns their count."""
    verts, nverts, radius, pairs, d_hat = model.vertices, model.num_vertices, model.radius, model.pairs, model.contact_distance
    count = 0
    for q in range(pairs.shape[0]):
        i, j = pairs[q, 0], pairs[q, 1]
        cx, cy, reach = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], radius[i] + radius[j] + d_hat
        if cx * cx + cy * cy >= reach * reach:  # (squared distances: math.hypot costs a sixth of a push)
            continue
        for way in range(2):
            a, b = (i, j) if way == 0 else (j, i)
            ca, sa = math.cos(p[a, 2]), math.sin(p[a, 2])
            rb = radius[b] + d_hat
            for v in range(nverts[a]):
                wx = ca * verts[a, v, 0] - sa * verts[a, v, 1] + p[a, 0] - p[b, 0]
                wy = sa * verts[a, v, 0] + ca * verts[a, v, 1] + p[a, 1] - p[b, 1]
                if wx * wx + wy * wy < rb * rb:
                    stencils[count, 0], stencils[count, 1], stencils[count, 2], stencils[count, 3] = a, b, v, q
                    count += 1
    return count


@nb.njit(**_JIT)
def _friction(p, fric, nfric, slip, grad, hess, order, g6, h6):
    """Lagged friction (rows of ``fric``: i, j, vertex, contact point, tangent, normal force, mu);
    returns its value and accumulates its gradient and exact Hessian when ``order`` asks."""
    value = 0.0
    for f in range(nfric):
        i, j = int(fric[f, 0]), int(fric[f, 1])
        rx, ry = _offset(p, i, fric[f, 2], fric[f, 3], j, fric[f, 4], fric[f, 5])
        tx, ty = fric[f, 6], fric[f, 7]
        u = tx * rx + ty * ry
        f0, f1, f2 = _mollifier(abs(u), slip)
        scale = fric[f, 9] * fric[f, 8]
        value += scale * f0
        if order >= 1:
            gu = scale * f1 * (1.0 if u > 0 else (-1.0 if u < 0 else 0.0))
            hu = scale * f2
            _two_point(p, i, fric[f, 2], fric[f, 3], j, fric[f, 4], fric[f, 5], grad, hess, order,
                       gu * tx, gu * ty, hu * tx * tx, hu * tx * ty, hu * ty * ty, g6, h6)
    return value


@nb.njit(**_JIT)
def _energy_scratch(model):
    """Work arrays of :func:`_energy_into`: a stencil's gradient, Hessian and Jacobian, and the contact stencils."""
    return (np.empty(6), np.zeros((6, 6)), np.empty((2, 6)),
            np.empty((2 * model.pairs.shape[0] * model.vertices.shape[1], 4), dtype=np.int64))


@nb.njit(**_JIT)
def _energy(p, p0, force, model, fric, nfric, grad, hess, order):
    """Ψ at poses p (N, 3), accumulating the gradient and exact Hessian when ``order`` asks."""
    return _energy_into(p, p0, force, model, fric, nfric, grad, hess, order, _energy_scratch(model))


@nb.njit(**_JIT)
def _energy_into(p, p0, force, model, fric, nfric, grad, hess, order, scratch):
    """:func:`_energy` with its work arrays ``scratch`` (:func:`_energy_scratch`) passed in, for the Newton loop."""
    g6, h6, jac, stencils = scratch
    (verts, nverts, mass, moment, radius, pairs, pair_mu, joints, anchors,
     dt, kd, kappa, s_hat, slip, jk, d_hat) = model
    n = p.shape[0]
    if order >= 1:
        grad[:] = 0.0
    if order >= 2:
        hess[:, :] = 0.0
    value = 0.0
    for k in range(n):  # damping (table friction)
        kl, kr = kd * mass[k] / dt**2, kd * moment[k] / dt**2
        dcx, dcy, dth = p[k, 0] - p0[k, 0], p[k, 1] - p0[k, 1], p[k, 2] - p0[k, 2]
        half = math.sin(dth / 2)
        value += 0.5 * kl * (dcx * dcx + dcy * dcy) + 2 * kr * half * half
        if order >= 1:
            grad[3 * k] += kl * dcx
            grad[3 * k + 1] += kl * dcy
            grad[3 * k + 2] += kr * math.sin(dth)
        if order >= 2:
            hess[3 * k, 3 * k] += kl
            hess[3 * k + 1, 3 * k + 1] += kl
            hess[3 * k + 2, 3 * k + 2] += kr * math.cos(dth)
    for a in range(3):  # bounded force on the pusher
        value -= force[a] * p[0, a]
        if order >= 1:
            grad[a] -= force[a]
    for k in range(_broad_phase(p, model, stencils)):  # contact barrier
        a, b, v = stencils[k, 0], stencils[k, 1], stencils[k, 2]
        e = _contact(p, a, b, verts[a, v, 0], verts[a, v, 1], verts, nverts, kappa, s_hat, grad, hess, order, g6, h6, jac)
        if e == np.inf:
            return np.inf
        value += e
    value += _friction(p, fric, nfric, slip, grad, hess, order, g6, h6)
    for h in range(joints.shape[0]):  # hinges
        i, j = joints[h, 0], joints[h, 1]
        rx, ry = _offset(p, i, anchors[h, 0, 0], anchors[h, 0, 1], j, anchors[h, 1, 0], anchors[h, 1, 1])
        value += 0.5 * jk * (rx * rx + ry * ry)
        if order >= 1:
            _two_point(p, i, anchors[h, 0, 0], anchors[h, 0, 1], j, anchors[h, 1, 0], anchors[h, 1, 1], grad, hess,
                       order, jk * rx, jk * ry, jk, 0.0, jk, g6, h6)
    return value


@nb.njit(**_JIT)
def _lag_friction(p0, model, fric):
    (verts, nverts, mass, moment, radius, pairs, pair_mu, joints, anchors,
     dt, kd, kappa, s_hat, slip, jk, d_hat) = model
    count = 0
    stencils = np.empty((2 * pairs.shape[0] * verts.shape[1], 4), dtype=np.int64)
    for k in range(_broad_phase(p0, model, stencils)):
        a, b, v, q = stencils[k, 0], stencils[k, 1], stencils[k, 2], stencils[k, 3]
        if pair_mu[q] <= 0:
            continue
        ca, sa = math.cos(p0[a, 2]), math.sin(p0[a, 2])
        cb, sb = math.cos(p0[b, 2]), math.sin(p0[b, 2])
        vx, vy = verts[a, v, 0], verts[a, v, 1]
        wx, wy = ca * vx - sa * vy + p0[a, 0], sa * vx + ca * vy + p0[a, 1]
        qx, qy = cb * (wx - p0[b, 0]) + sb * (wy - p0[b, 1]), -sb * (wx - p0[b, 0]) + cb * (wy - p0[b, 1])
        dx, dy, s, on_edge, nx, ny, inside = _closest(qx, qy, verts[b], nverts[b])
        if s >= s_hat:
            continue
        _, b1, _ = _barrier(s, s_hat)
        d = math.sqrt(s)
        nlx, nly = dx / d, dy / d
        tlx, tly = -nly, nlx  # perp of the local normal, rotated to the world
        fric[count, 0], fric[count, 1] = a, b
        fric[count, 2], fric[count, 3] = vx, vy
        fric[count, 4], fric[count, 5] = qx - dx, qy - dy
        fric[count, 6], fric[count, 7] = cb * tlx - sb * tly, sb * tlx + cb * tly
        fric[count, 8] = kappa * (-b1) * 2 * d
        fric[count, 9] = pair_mu[q]
        count += 1
    return count


@nb.njit(**_JIT)
def _overlap(p, model):
    """Exact separating-axis test over the pairs whose bounding circles intersect."""
    verts, nverts, radius, pairs = model.vertices, model.num_vertices, model.radius, model.pairs
    for q in range(pairs.shape[0]):
        i, j = pairs[q, 0], pairs[q, 1]
        cx, cy, reach = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], radius[i] + radius[j]
        if cx * cx + cy * cy >= reach * reach:
            continue
        wi = np.empty((nverts[i], 2))
        wj = np.empty((nverts[j], 2))
        for w, k in ((wi, i), (wj, j)):
            c, s = math.cos(p[k, 2]), math.sin(p[k, 2])
            for v in range(nverts[k]):
                w[v, 0] = c * verts[k, v, 0] - s * verts[k, v, 1] + p[k, 0]
                w[v, 1] = s * verts[k, v, 0] + c * verts[k, v, 1] + p[k, 1]
        separated = False
        for w in (wi, wj):
            m = w.shape[0]
            for e in range(m):
                e1 = e + 1 if e + 1 < m else 0
                nx, ny = w[e1, 1] - w[e, 1], w[e, 0] - w[e1, 0]  # an outward normal (unnormalised)
                amin, amax, bmin, bmax = np.inf, -np.inf, np.inf, -np.inf
                for v in range(wi.shape[0]):
                    d = wi[v, 0] * nx + wi[v, 1] * ny
                    amin, amax = min(amin, d), max(amax, d)
                for v in range(wj.shape[0]):
                    d = wj[v, 0] * nx + wj[v, 1] * ny
                    bmin, bmax = min(bmin, d), max(bmax, d)
                if amax <= bmin or bmax <= amin:
                    separated = True
                    break
            if separated:
                break
        if not separated:
            return True
    return False


@nb.njit(**_JIT)
def _cholesky(a):
    """The lower Cholesky factor of ``a`` and whether ``a`` was positive definite."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for r in range(n):
        for c in range(r + 1):
            acc = a[r, c]
            for k in range(c):
                acc -= low[r, k] * low[c, k]
            if r == c:
                if not acc > 0:
                    return low, False
                low[r, r] = math.sqrt(acc)
            else:
                low[r, c] = acc / low[c, c]
    return low, True


@nb.njit(**_JIT)
def _cholesky_solve(low, b):
    """``x`` with ``L Lᵀ x = b``."""
    n = b.shape[0]
    y = np.empty(n)
    for r in range(n):
        acc = b[r]
        for k in range(r):
            acc -= low[r, k] * y[k]
        y[r] = acc / low[r, r]
    x = np.empty(n)
    for r in range(n - 1, -1, -1):
        acc = y[r]
        for k in range(r + 1, n):
            acc -= low[k, r] * x[k]
        x[r] = acc / low[r, r]
    return x


@nb.njit(**_JIT)
def _direction(hess, grad):
    """The torch path's Newton direction: regularised Cholesky, abs-eigenvalue fallback."""
    n = grad.shape[0]
    scale = 0.0
    for k in range(n):
        scale += abs(hess[k, k])
    scale /= n
    a = hess.copy()
    for k in range(n):
        a[k, k] += 1e-14 * scale
    low, ok = _cholesky(a)
    if ok:
        x = _cholesky_solve(low, -grad)
        if np.all(np.isfinite(x)):
            return x
    evals, evecs = np.linalg.eigh(hess)
    evals = np.maximum(np.abs(evals), 1e-8 * scale)
    return evecs @ ((evecs.T @ -grad) / evals)


@nb.njit(**_JIT)
def _hinge_stencils(p, model, r, jr):
    """The hinges' anchor offsets ``r (2H,)`` at poses p and their Jacobians ``jr (H, 2, 6)`` with
    respect to the pose dofs of the two hinged bodies (stencil order)."""
    joints, anchors = model.joints, model.anchors
    for h in range(joints.shape[0]):
        i, j = joints[h, 0], joints[h, 1]
        ax, ay, bx, by = anchors[h, 0, 0], anchors[h, 0, 1], anchors[h, 1, 0], anchors[h, 1, 1]
        r[2 * h], r[2 * h + 1] = _offset(p, i, ax, ay, j, bx, by)
        _offset_jacobian(p, i, ax, ay, j, bx, by, jr[h])


@nb.njit(**_JIT)
def _hinge_along(jr, model, dx, along):
    """``along (2H,)``: the hinges' Jacobian applied to the step ``dx (N, 3)``."""
    joints = model.joints
    for h in range(joints.shape[0]):
        for row in range(2):
            acc = 0.0
            for side in range(2):
                b = joints[h, side]
                for c in range(3):
                    acc += jr[h, row, 3 * side + c] * dx[b, c]
            along[2 * h + row] = acc


@nb.njit(**_JIT)
def _hinge_correction(cand, target, model, reach, r, jr, gram):
    """The trial poses ``cand`` with the hinges' second-order correction (the torch path's
    :meth:`rtg.sim.problem.StepProblem.trial_point`): the smallest move, in the metric of the
    bodies' masses and moments, that brings the anchor offsets from ``r(cand)`` to their
    linearisation ``target`` along the Newton step; skipped where some vertex would move more than
    ``reach``. ``r``, ``jr`` and ``gram`` are work arrays."""
    joints, mass, moment, radius = model.joints, model.mass, model.moment, model.radius
    n, H = cand.shape[0], joints.shape[0]
    _hinge_stencils(cand, model, r, jr)
    gram[:, :] = 0.0  # J W⁻¹ Jᵀ, from the bodies two hinges share
    for h in range(H):
        for g in range(H):
            for sh in range(2):
                for sg in range(2):
                    b = joints[h, sh]
                    if b != joints[g, sg]:
                        continue
                    for c in range(3):
                        w = 1.0 / (moment[b] if c == 2 else mass[b])
                        for u in range(2):
                            for v in range(2):
                                gram[2 * h + u, 2 * g + v] += jr[h, u, 3 * sh + c] * w * jr[g, v, 3 * sg + c]
    low, ok = _cholesky(gram)
    if not ok:
        return cand
    y = _cholesky_solve(low, r - target)
    delta = np.zeros((n, 3))
    for h in range(H):
        for side in range(2):
            b = joints[h, side]
            for c in range(3):
                w = 1.0 / (moment[b] if c == 2 else mass[b])
                delta[b, c] -= w * (jr[h, 0, 3 * side + c] * y[2 * h] + jr[h, 1, 3 * side + c] * y[2 * h + 1])
    for k in range(n):
        if math.hypot(delta[k, 0], delta[k, 1]) + radius[k] * abs(delta[k, 2]) > reach:
            return cand
    return cand + delta


@nb.njit(**_JIT)
def _solve_step(p0, pm, force, model, fric, nfric, options, out):
    """One quasi-static time step from p0; writes p1 into ``out``; returns (iterations, converged)."""
    max_it, tol, max_travel, max_rot, max_ls = int(options[0]), options[1], options[2], options[3], int(options[4])
    radius = model.radius
    n = p0.shape[0]
    grad = np.zeros(3 * n)
    scratch = _energy_scratch(model)
    hess = np.zeros((3 * n, 3 * n))
    hinges = model.joints.shape[0] > 0 and options[5] > 0
    r0, r = np.empty(2 * model.joints.shape[0]), np.empty(2 * model.joints.shape[0])
    jr0, jr = np.empty((model.joints.shape[0], 2, 6)), np.empty((model.joints.shape[0], 2, 6))
    along, gram = np.zeros(r0.shape[0]), np.empty((r0.shape[0], r0.shape[0]))
    # predictor 2 p0 - pm, halved until feasible
    p = p0.copy()
    t = 1.0
    for _ in range(4):
        cand = p0 + t * (p0 - pm)
        if np.isfinite(_energy_into(cand, p0, force, model, fric, nfric, grad, hess, 0, scratch)) and not _overlap(cand, model):
            p = cand
            break
        t *= 0.5
    value = _energy_into(p, p0, force, model, fric, nfric, grad, hess, 2, scratch)
    iterations = 0
    converged = False
    eps = np.finfo(np.float64).eps
    for it in range(max_it + 1):
        dx = _direction(hess, grad).reshape(n, 3)
        disp = 0.0
        rot = 0.0
        for k in range(n):
            disp = max(disp, math.hypot(dx[k, 0], dx[k, 1]) + radius[k] * abs(dx[k, 2]))
            rot = max(rot, abs(dx[k, 2]))
        if disp <= tol:
            converged = True
            break
        if it == max_it:
            break
        alpha = min(max_travel / disp, max_rot / rot if rot > 0 else np.inf, 1.0)
        slope = 0.0
        flat = dx.reshape(-1)
        for k in range(3 * n):
            slope += grad[k] * flat[k]
        noise = 64 * eps * abs(value)
        iterations += 1
        if hinges:
            _hinge_stencils(p, model, r0, jr0)
            _hinge_along(jr0, model, dx, along)
        accepted = False
        for _ in range(max_ls + 1):
            cand = p + alpha * dx
            if hinges:
                cand = _hinge_correction(cand, r0 + alpha * along, model, alpha * disp, r, jr, gram)
            trial = _energy_into(cand, p0, force, model, fric, nfric, grad, hess, 0, scratch)
            if np.isfinite(trial) and trial <= value + 1e-4 * alpha * slope + noise and not _overlap(cand, model):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:  # stalled: keep the last feasible iterate, not converged
            break
        p = cand
        value = _energy_into(p, p0, force, model, fric, nfric, grad, hess, 2, scratch)
    out[:, :] = p
    return iterations, converged


@nb.njit(**_JIT)
def max_friction_stencils(model):
    """An upper bound on the lagged friction stencils of one scene (rows of its ``fric`` array)."""
    return 2 * model.pairs.shape[0] * model.vertices.shape[1] + 1


@nb.njit(**_JIT)
def tracking_force(p0, tx, ty, params, m0, i0, force):
    """The bounded pusher force of the tracking law (:func:`rtg.sim.push.tracking_control`) into
    ``force (3,)``: the pusher's own damping gradient at the target ``(tx, ty, 0)``, through the tanh
    bound. Returns a bitmask of the saturated components (bit a set: component a is at its bound)."""
    dt, kd, force_bound, torque_bound = params[0], params[1], params[2], params[3]
    limit = math.tanh(10.0)
    fx = kd * m0 / dt**2 * (tx - p0[0, 0])
    fy = kd * m0 / dt**2 * (ty - p0[0, 1])
    ft = kd * i0 / dt**2 * math.sin(0.0 - p0[0, 2])
    saturated = 0
    for a, (fv, bound) in enumerate(((fx, force_bound), (fy, force_bound), (ft, torque_bound))):
        ratio = fv / bound
        if abs(ratio) >= limit:
            saturated |= 1 << a
        raw = math.atanh(min(max(ratio, -limit), limit))
        force[a] = bound * math.tanh(raw)
    return saturated


@nb.njit(parallel=True, cache=True)
def _drive_batch(state, start, disp, substeps, model, params, options, out, poses, iterations, converged, overlaps):
    """All pushes of a batch; each element runs its sub-steps sequentially, elements in parallel.

    ``poses[e, k]`` receives the poses after sub-step k (k = 0: the input).

    ``overlaps[e]`` is 1 if the input state of element e overlaps (then it is not simulated) and
    2 if its output does (which the solver's invariants rule out).
    """
    bsz, n = state.shape[0], state.shape[1]
    dt = params[0]
    m0, i0 = model.mass[0], model.moment[0]
    max_fric = max_friction_stencils(model)
    for e in nb.prange(bsz):
        p0 = state[e, :, :3].copy()
        vel = state[e, :, 3:].copy()
        if _overlap(p0, model):
            overlaps[e] = 1
            out[e] = state[e]
            poses[e, :] = p0
            continue
        poses[e, 0] = p0
        p1 = np.empty((n, 3))
        fric = np.zeros((max_fric, 10))
        force = np.empty(3)
        its = 0
        conv = True
        for k in range(1, substeps + 1):
            tx, ty = start[e, 0] + k / substeps * disp[e, 0], start[e, 1] + k / substeps * disp[e, 1]
            tracking_force(p0, tx, ty, params, m0, i0, force)
            pm = p0 - dt * vel
            nfric = _lag_friction(p0, model, fric)
            it, ok = _solve_step(p0, pm, force, model, fric, nfric, options, p1)
            its += it
            conv = conv and ok
            vel = (p1 - p0) / dt
            p0 = p1.copy()
            poses[e, k] = p0
        out[e, :, :3] = p0
        out[e, :, 3:] = 0.0
        if _overlap(p0, model):
            overlaps[e] = 2
        iterations[e] = its
        converged[e] = conv


class CompiledModel(NamedTuple):
    """The scene and physics constants of a simulator as the numba kernels take them (float64 / int64 arrays)."""

    vertices: np.ndarray  # (N, V, 2) body-frame polygons, padded
    num_vertices: np.ndarray  # (N,)
    mass: np.ndarray  # (N,)
    moment: np.ndarray  # (N,)
    radius: np.ndarray  # (N,) bounding circles
    pairs: np.ndarray  # (P, 2) collision pairs
    pair_friction: np.ndarray  # (P,) friction coefficient of each pair
    joints: np.ndarray  # (H, 2) hinged bodies
    anchors: np.ndarray  # (H, 2, 2) their anchors, body frames
    dt: float
    damping: float
    contact_stiffness: float
    squared_distance: float  # ŝ = d̂²: the barrier acts on squared distances below it
    friction_slip: float
    joint_stiffness: float
    contact_distance: float  # d̂


def compiled_model(sim) -> tuple[CompiledModel, np.ndarray]:
    """``(model, params)`` of ``sim`` for the kernels, built once per simulator; ``params`` holds the
    tracking law's constants ``(dt, damping, force bound, torque bound)``."""
    cached = _MODELS.get(sim)
    if cached is None:
        st, prm = sim.tensors, sim.params
        model = CompiledModel(
            st.vertices.double().cpu().numpy(), st.vertex_mask.sum(1).cpu().numpy().astype(np.int64),
            st.mass.double().cpu().numpy(), st.moment.double().cpu().numpy(), st.radius.double().cpu().numpy(),
            st.collision_pairs.cpu().numpy().astype(np.int64), st.pair_friction.double().cpu().numpy(),
            st.joint_bodies.cpu().numpy().astype(np.int64).reshape(-1, 2),
            st.joint_anchors.double().cpu().numpy().reshape(-1, 2, 2),
            float(prm.dt), float(prm.damping), float(prm.contact_stiffness), float(prm.contact_distance**2),
            float(prm.friction_slip), float(prm.joint_stiffness), float(prm.contact_distance))
        cached = _MODELS[sim] = (model, np.array([prm.dt, prm.damping, prm.force_bound, prm.torque_bound]))
    return cached


def drive_pusher_compiled(sim, state: np.ndarray, start: np.ndarray, disp: np.ndarray, substeps: int):
    """Run :func:`rtg.sim.drive_pusher`'s sub-steps for ``state (B, N, 6)`` (pusher already placed).

    Returns ``(state, poses, iterations, converged)`` as numpy arrays; ``poses (B, substeps + 1, N, 3)``
    holds the poses after every sub-step (index 0: the input).

    Raises:
        ValueError: if an input state has overlapping bodies.
        RuntimeError: if an output state does (a bug, never hidden).
    """
    model, params = compiled_model(sim)
    st, opt = sim.tensors, sim.newton
    tol = opt.tolerance  # the compiled path runs in float64 only
    max_travel = min(opt.max_step, 0.5 * float(st.inradius.min()))
    options = np.array([opt.max_iterations, tol, max_travel, opt.max_rotation, opt.max_line_search,
                        float(opt.hinge_correction)], dtype=np.float64)
    out = np.empty_like(state)
    poses = np.empty((state.shape[0], int(substeps) + 1, state.shape[1], 3))
    iterations = np.zeros(state.shape[0], dtype=np.int64)
    converged = np.zeros(state.shape[0], dtype=np.bool_)
    overlaps = np.zeros(state.shape[0], dtype=np.int64)
    _drive_batch(np.ascontiguousarray(state), np.ascontiguousarray(start), np.ascontiguousarray(disp), int(substeps),
                 model, params, options, out, poses, iterations, converged, overlaps)
    if (overlaps == 1).any():
        raise ValueError(f"state has overlapping bodies in batch elements {np.nonzero(overlaps == 1)[0].tolist()}")
    if (overlaps == 2).any():
        raise RuntimeError(f"compiled push returned overlapping bodies in batch elements "
                           f"{np.nonzero(overlaps == 2)[0].tolist()}")
    return out, poses, iterations, converged
