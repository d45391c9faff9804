"""The compiled (numba) engine of the quasi-static push, for CPU rollouts: its assembly and Newton loop.

The torch implementation (:mod:`rtg.sim.problem`, :mod:`rtg.sim.newton`) is the reference and the
differentiable one; this engine runs the *same* algorithm one batch element at a time in machine
code, in parallel over the batch, as MuJoCo's C engine beside MJX. Every term keeps both of its
forms in one module, the compiled one named ``*_compiled``: the barrier
(:mod:`rtg.sim.terms.barrier`), the friction mollifier (:mod:`~rtg.sim.terms.mollifier`), contact
candidates and stencils (:mod:`~rtg.sim.terms.contact`), lagged friction and hinges
(:mod:`~rtg.sim.terms.two_point`), damping (:mod:`~rtg.sim.terms.body`), the world offset and its
Jacobian (:mod:`~rtg.sim.terms.kinematics`) and the overlap test (:mod:`rtg.sim.geometry`);
``tests/sim/test_parity.py`` compares each pair on random inputs. Here: the named model
(:class:`CompiledModel`, built once per simulator), Ψ as the sum of those terms
(:meth:`rtg.sim.problem.StepProblem.evaluate`), the Newton direction with its abs-eigenvalue
fallback, the hinges' second-order correction of each trial step
(:meth:`~rtg.sim.problem.StepProblem.trial_point`), the constant-velocity predictor made feasible by
halving, the trust region, Armijo backtracking with the feasibility tests and the convergence test
(:func:`rtg.sim.newton.newton_solve`), and the tracking force (:func:`rtg.sim.push.tracking_control`).
Results agree with the torch path to round-off (``tests/sim/test_fast_push.py``). Used by
:func:`rtg.sim.push` for quasi-static simulators on the CPU with the ``"ipc"`` barrier and
``hessian="exact"``.
"""

from __future__ import annotations

import math
import weakref
from typing import NamedTuple

import numba as nb
import numpy as np

from rtg.sim.geometry import overlaps_compiled
from rtg.sim.terms.body import damping_compiled
from rtg.sim.terms.contact import contact_candidates_compiled, contact_stencil_compiled
from rtg.sim.terms.kinematics import world_offset_compiled, world_offset_jacobian_compiled
from rtg.sim.terms.two_point import friction_compiled, hinge_compiled, lagged_friction_compiled
from rtg.sim.work_sharing import run_shared

__all__ = [
    "CompiledModel", "compiled_model", "drive_pusher_compiled", "energy_compiled", "max_friction_stencils",
    "tracking_force", "tracking_force_jacobian",
]

_JIT = dict(cache=True)
_MODELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # simulator -> (model, params)


@nb.njit(**_JIT)
def _energy_scratch(model):
    """Work arrays of :func:`_energy_into`: a stencil's gradient, Hessian and Jacobian, and the contact stencils."""
    return (np.empty(6), np.zeros((6, 6)), np.empty((2, 6)),
            np.empty((2 * model.pairs.shape[0] * model.vertices.shape[1], 4), dtype=np.int64))


@nb.njit(**_JIT)
def energy_compiled(p, p0, force, model, fric, nfric, grad, hess, order):
    """Ψ at poses p (N, 3), accumulating the gradient and exact Hessian when ``order`` asks."""
    return _energy_into(p, p0, force, model, fric, nfric, grad, hess, order, _energy_scratch(model))


@nb.njit(**_JIT)
def _energy_into(p, p0, force, model, fric, nfric, grad, hess, order, scratch):
    """:func:`energy_compiled` with its work arrays ``scratch`` (:func:`_energy_scratch`) passed in, for the Newton loop:
    the sum of the terms of :meth:`rtg.sim.problem.StepProblem.evaluate`, each from its module's compiled form."""
    g6, h6, jac, stencils = scratch
    verts, nverts, joints, anchors = model.vertices, model.num_vertices, model.joints, model.anchors
    if order >= 1:
        grad[:] = 0.0
    if order >= 2:
        hess[:, :] = 0.0
    value = 0.0
    for k in range(p.shape[0]):  # damping (table friction)
        value += damping_compiled(p, p0, k, model.mass[k], model.moment[k], model.dt, model.damping, grad, hess, order)
    for a in range(3):  # the bounded force on the pusher (body.external_force): linear in p
        value -= force[a] * p[0, a]
        if order >= 1:
            grad[a] -= force[a]
    for k in range(contact_candidates_compiled(p, model, stencils)):  # contact barrier
        a, b, v = stencils[k, 0], stencils[k, 1], stencils[k, 2]
        e = contact_stencil_compiled(p, a, b, verts[a, v, 0], verts[a, v, 1], verts, nverts, model.contact_stiffness,
                                     model.squared_distance, grad, hess, order, g6, h6, jac)
        if e == np.inf:
            return np.inf
        value += e
    value += friction_compiled(p, fric, nfric, model.friction_slip, grad, hess, order, g6, h6)
    for h in range(joints.shape[0]):  # hinges
        value += hinge_compiled(p, joints[h, 0], anchors[h, 0, 0], anchors[h, 0, 1], joints[h, 1], anchors[h, 1, 0],
                                anchors[h, 1, 1], model.joint_stiffness, grad, hess, order, g6, h6)
    return value


@nb.njit(**_JIT)
def _cholesky(a, low, first):
    """The lower Cholesky factor of ``a`` into ``low``; whether ``a`` was positive definite.

    Row r of the factor is zero left of row r's first non-zero of ``a`` (``first[r]``, its envelope),
    so only the products inside both rows' envelopes are summed, in the dense order: the same
    factor, cheaper for the block-sparse Hessians of a few touching bodies. Entries of ``low``
    left of the envelope are not written (:func:`_cholesky_solve` reads none)."""
    n = a.shape[0]
    for r in range(n):
        f = 0
        while f < r and a[r, f] == 0.0:
            f += 1
        first[r] = f
        for c in range(f, r + 1):
            acc = a[r, c]
            for k in range(max(f, first[c]), c):
                acc -= low[r, k] * low[c, k]
            if r == c:
                if not acc > 0:
                    return False
                low[r, r] = math.sqrt(acc)
            else:
                low[r, c] = acc / low[c, c]
    return True


@nb.njit(**_JIT)
def _cholesky_solve(low, first, b, y, x):
    """``x`` with ``L Lᵀ x = b`` for the factor and envelope of :func:`_cholesky` (``y``: work array);
    whether ``x`` is finite."""
    n = b.shape[0]
    for r in range(n):
        acc = b[r]
        for k in range(first[r], r):
            acc -= low[r, k] * y[k]
        y[r] = acc / low[r, r]
    finite = True
    for r in range(n - 1, -1, -1):
        acc = y[r]
        for k in range(r + 1, n):
            if first[k] <= r:
                acc -= low[k, r] * x[k]
        x[r] = acc / low[r, r]
        finite = finite and math.isfinite(x[r])
    return finite


@nb.njit(**_JIT)
def _solver_scratch(n):
    """Work arrays of :func:`_direction` and :func:`_cholesky` for an n × n system: ``(a, low, first, y, x)``."""
    return np.empty((n, n)), np.empty((n, n)), np.empty(n, dtype=np.int64), np.empty(n), np.empty(n)


@nb.njit(**_JIT)
def _direction(hess, grad, scratch):
    """The torch path's Newton direction: regularised Cholesky, abs-eigenvalue fallback
    (:func:`_projected_direction`). ``scratch``: :func:`_solver_scratch`; the direction is returned
    in its ``x`` unless the fallback ran."""
    n = grad.shape[0]
    scale = 0.0
    for k in range(n):
        scale += abs(hess[k, k])
    scale /= n
    if _regularised_solve(hess, -grad, scale, scratch):
        return scratch[4]
    return _projected_direction(hess, grad, scale)


@nb.njit(**_JIT)
def _regularised_solve(hess, rhs, scale, scratch):
    """``x`` (``scratch[4]``) with ``(H + 1e-14 · scale · I) x = rhs`` by Cholesky; whether that was
    positive definite and ``x`` finite."""
    a, low, first, y, x = scratch
    a[:, :] = hess
    for k in range(a.shape[0]):
        a[k, k] += 1e-14 * scale
    return _cholesky(a, low, first) and _cholesky_solve(low, first, rhs, y, x)


@nb.njit(**_JIT)
def _touching_bodies(hess, label):
    """Groups of bodies coupled through non-zero 3 × 3 blocks of ``hess`` (touching or hinged, directly
    or through others): ``label[b]`` is body b's group; returns the number of groups."""
    bodies = label.shape[0]
    label[:] = -1
    stack = np.empty(bodies, dtype=np.int64)
    groups = 0
    for seed in range(bodies):
        if label[seed] >= 0:
            continue
        label[seed], stack[0], top = groups, seed, 1
        while top > 0:
            top -= 1
            b = stack[top]
            for c in range(bodies):
                if label[c] < 0 and np.any(hess[3 * b:3 * b + 3, 3 * c:3 * c + 3] != 0.0):
                    label[c], stack[top] = groups, c
                    top += 1
        groups += 1
    return groups


@nb.njit(**_JIT)
def _projected_direction(hess, grad, scale):
    """``-|H|⁻¹ g`` with ``|H|`` the Hessian's eigenvalues replaced by their absolute values, floored at
    ``1e-8 · scale`` (the torch path's fallback, ``rtg.sim.newton._newton_direction``), one group of
    :func:`_touching_bodies` at a time: ``H`` is block-diagonal over them, so this is the whole
    matrix's projection, and only the groups whose Cholesky fails pay for an eigendecomposition, of
    their own few bodies rather than the whole scene. A positive-definite group is solved by
    Cholesky: the same direction unless one of its eigenvalues lies below the floor."""
    n = grad.shape[0]
    label = np.empty(n // 3, dtype=np.int64)
    groups = _touching_bodies(hess, label)
    if groups == 1:  # (a hinged chain under the pusher: one group)
        evals, evecs = np.linalg.eigh(hess)
        return evecs @ ((evecs.T @ -grad) / np.maximum(np.abs(evals), 1e-8 * scale))
    x = np.empty(n)
    for group in range(groups):
        dofs = np.array([3 * b + c for b in range(n // 3) if label[b] == group for c in range(3)])
        m = dofs.shape[0]
        sub, rhs = np.empty((m, m)), np.empty(m)
        for r in range(m):
            rhs[r] = -grad[dofs[r]]
            for c in range(m):
                sub[r, c] = hess[dofs[r], dofs[c]]
        solver = _solver_scratch(m)
        if _regularised_solve(sub, rhs, scale, solver):
            x[dofs] = solver[4]
        else:
            evals, evecs = np.linalg.eigh(sub)
            x[dofs] = evecs @ ((evecs.T @ rhs) / np.maximum(np.abs(evals), 1e-8 * scale))
    return x


@nb.njit(**_JIT)
def _hinge_stencils(p, model, r, jr):
    """The hinges' anchor offsets ``r (2H,)`` at poses p and their Jacobians ``jr (H, 2, 6)`` with
    respect to the pose dofs of the two hinged bodies (stencil order)."""
    joints, anchors = model.joints, model.anchors
    for h in range(joints.shape[0]):
        i, j = joints[h, 0], joints[h, 1]
        ax, ay, bx, by = anchors[h, 0, 0], anchors[h, 0, 1], anchors[h, 1, 0], anchors[h, 1, 1]
        r[2 * h], r[2 * h + 1] = world_offset_compiled(p, i, ax, ay, j, bx, by)
        world_offset_jacobian_compiled(p, i, ax, ay, j, bx, by, jr[h])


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
def _hinge_correction(cand, target, model, reach, r, jr, gram, solver):
    """The trial poses ``cand`` with the hinges' second-order correction (the torch path's
    :meth:`rtg.sim.problem.StepProblem.trial_point`): the smallest move, in the metric of the
    bodies' masses and moments, that brings the anchor offsets from ``r(cand)`` to their
    linearisation ``target`` along the Newton step; skipped where some vertex would move more than
    ``reach``. ``r``, ``jr``, ``gram`` and ``solver`` (:func:`_solver_scratch`) are work arrays."""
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
    _, low, first, work, y = solver
    if not _cholesky(gram, low, first):
        return cand
    _cholesky_solve(low, first, r - target, work, y)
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
    solver = _solver_scratch(3 * n)
    hinges = model.joints.shape[0] > 0 and options[5] > 0
    r0, r = np.empty(2 * model.joints.shape[0]), np.empty(2 * model.joints.shape[0])
    jr0, jr = np.empty((model.joints.shape[0], 2, 6)), np.empty((model.joints.shape[0], 2, 6))
    along, gram = np.zeros(r0.shape[0]), np.empty((r0.shape[0], r0.shape[0]))
    hinge_solver = _solver_scratch(r0.shape[0])
    # predictor 2 p0 - pm, halved until feasible
    p = p0.copy()
    t = 1.0
    for _ in range(4):
        cand = p0 + t * (p0 - pm)
        feasible = np.isfinite(_energy_into(cand, p0, force, model, fric, nfric, grad, hess, 0, scratch))
        if feasible and not overlaps_compiled(cand, model):
            p = cand
            break
        t *= 0.5
    value = _energy_into(p, p0, force, model, fric, nfric, grad, hess, 2, scratch)
    iterations = 0
    converged = False
    eps = np.finfo(np.float64).eps
    for it in range(max_it + 1):
        dx = _direction(hess, grad, solver).reshape(n, 3)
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
                cand = _hinge_correction(cand, r0 + alpha * along, model, alpha * disp, r, jr, gram, hinge_solver)
            trial = _energy_into(cand, p0, force, model, fric, nfric, grad, hess, 0, scratch)
            decrease = trial <= value + 1e-4 * alpha * slope + noise
            if np.isfinite(trial) and decrease and not overlaps_compiled(cand, model):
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



@nb.njit(**_JIT)
def tracking_force_jacobian(p0, params, m0, i0, saturated, d_pose, d_start):
    """The derivative of ``−force`` (what Ψ's gradient holds on the pusher) of :func:`tracking_force`, added
    into ``d_pose[:3, :3]`` (with respect to the pusher's pose ``p0[0]``) and ``d_start[:2, :2]`` (with
    respect to the start of the target's path); zero in the components that ``saturated`` marks."""
    dt, kd = params[0], params[1]
    gain, spin = kd * m0 / dt**2, kd * i0 / dt**2
    for a in range(2):  # force_a = gain (start_a + fraction · displacement_a − p0_a)
        if not (saturated >> a) & 1:
            d_pose[a, a] += gain
            d_start[a, a] -= gain
    if not (saturated >> 2) & 1:  # torque = spin sin(−θ0)
        d_pose[2, 2] += spin * math.cos(p0[0, 2])

@nb.njit(parallel=True, nogil=True, cache=True)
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
        if overlaps_compiled(p0, model):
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
            nfric = lagged_friction_compiled(p0, model, fric)
            it, ok = _solve_step(p0, pm, force, model, fric, nfric, options, p1)
            its += it
            conv = conv and ok
            vel = (p1 - p0) / dt
            p0 = p1.copy()
            poses[e, k] = p0
        out[e, :, :3] = p0
        out[e, :, 3:] = 0.0
        if overlaps_compiled(p0, model):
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
    state, start, disp = np.ascontiguousarray(state), np.ascontiguousarray(start), np.ascontiguousarray(disp)

    def element(e: int) -> None:  # (each element is pushed alone: the same whichever thread runs it)
        one = slice(e, e + 1)
        _drive_batch(state[one], start[one], disp[one], int(substeps), model, params, options, out[one], poses[one],
                     iterations[one], converged[one], overlaps[one])

    if not run_shared(element, state.shape[0]):  # (rtg.sim.work_sharing: --overlap's main thread helps)
        _drive_batch(state, start, disp, int(substeps), model, params, options, out, poses, iterations, converged,
                     overlaps)
    if (overlaps == 1).any():
        raise ValueError(f"state has overlapping bodies in batch elements {np.nonzero(overlaps == 1)[0].tolist()}")
    if (overlaps == 2).any():
        raise RuntimeError(f"compiled push returned overlapping bodies in batch elements "
                           f"{np.nonzero(overlaps == 2)[0].tolist()}")
    return out, poses, iterations, converged
