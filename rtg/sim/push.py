"""Push-action dynamics: where the pusher starts, and how it is driven (docs/environments.md, *Actions*).

One function defines what a push does; the environments, forward replay and the benchmarks all
call :func:`push`. A push places the pusher (body 0) collision-free behind the chosen object by
the α rule of the paper (§5.1), then drives it along the push direction over ``substeps`` time
steps. At sub-step k the pusher tracks the target ``start + (k / h) · stride · d`` through the
bounded control: the raw control is chosen so that, unobstructed, the target is exactly the
pusher's next pose (the force is the gradient of the pusher's own inertia and damping at the
target), saturating at the force bound when obstructed. In quasi-static mode the bodies are at
rest afterwards, so the returned state has zero velocities.

Two backends run the sub-steps: ``"torch"`` (:meth:`Simulator.step`, the differentiable
reference) and ``"compiled"`` (:mod:`rtg.sim.fast_push`, the same solver in numba, ~50× faster).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np
import torch

from rtg.sim.fast_push import drive_pusher_compiled
from rtg.sim.geometry import edge_normals, polygons_overlap_compiled, transform_points
from rtg.sim.simulator import Simulator
from rtg.sim.terms.body import damping, inertia

__all__ = [
    "PUSH_BACKENDS", "PushResult", "aimed_body", "compiled_applies", "push", "drive_pusher", "object_starts",
    "pusher_overlaps", "pusher_start", "pusher_start_compiled", "tracking_control",
]

_MAX_RAW = 10.0  # |raw control| at saturation: tanh(10) = 1 - 4e-9
PUSH_BACKENDS = ("auto", "torch", "compiled")


def compiled_applies(sim: Simulator) -> bool:
    """Whether the compiled push (:mod:`rtg.sim.fast_push`) implements this simulator's physics."""
    return (sim.device.type == "cpu" and sim.mode == "quasi_static" and sim.dtype == torch.float64
            and sim.params.barrier == "ipc" and sim.newton.hessian == "exact")


class PushResult(NamedTuple):
    """Outcome of a batch of pushes, with the leading dims of the input state."""

    state: torch.Tensor  # (..., N, 6) state after the push
    pusher_start: torch.Tensor  # (..., 2) where the pusher was placed
    valid: torch.Tensor  # (...,) False where the pusher start overlapped a body (state unchanged)
    newton_iterations: torch.Tensor  # (...,) Newton iterations summed over the sub-steps
    converged: torch.Tensor  # (...,) every sub-step converged
    trajectory: torch.Tensor  # (..., substeps + 1, N, 3) poses after every sub-step (0: pusher placed)


def push(
    sim: Simulator,
    state: torch.Tensor,
    body: torch.Tensor,
    angle: torch.Tensor,
    stride: float = 2.0,
    substeps: int = 10,
    clearance: float | None = None,
    backend: str = "auto",
) -> PushResult:
    """Push ``body`` (index >= 1) along ``angle`` by ``stride``: the discrete push action.

    Args:
        sim: the simulator (body 0 of its scene is the pusher).
        state: ``(..., N, 6)`` states.
        body: ``(...)`` long indices of the bodies to push (1..N-1).
        angle: ``(...)`` push directions in radians.
        stride: pusher travel (> 0).
        substeps: time steps per push, h (>= 1).
        clearance: gap kept between the placed pusher and every body (default: the contact
            distance d̂, so the push starts with no contact force).
        backend: see :func:`drive_pusher`.

    Example:
        >>> import math, torch
        >>> from rtg.sim import Scene, Simulator, regular_polygon, rectangle
        >>> sim = Simulator(Scene([regular_polygon(12, 0.2, density=50.0), rectangle(1.0, 1.0)]))
        >>> s = torch.zeros(2, 6, dtype=torch.float64)
        >>> out = push(sim, s, torch.tensor(1), torch.tensor(0.0))
        >>> 1.5 < float(out.state[1, 0]) < 2.0     # the box moved about stride minus the approach
        True
    """
    state = torch.as_tensor(state)
    lead = state.shape[:-2]
    body = torch.as_tensor(body, device=state.device).expand(lead)
    angle = torch.as_tensor(angle, dtype=state.dtype, device=state.device).expand(lead)
    n = sim.num_bodies
    if ((body < 1) | (body >= n)).any():
        raise ValueError(f"body must be in 1..{n - 1} (body 0 is the pusher), got {body.unique().tolist()}")
    direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start = pusher_start(sim, state, body, direction, clearance)
    return drive_pusher(sim, state, start, stride * direction, substeps, backend)


def pusher_start(
    sim: Simulator, state: torch.Tensor, body: torch.Tensor, direction: torch.Tensor, clearance: float | None = None,
    jacobian: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The α rule: ``x_body + α d`` with α the largest negative value at which the pusher is clear.

    Exact: for each other body the α at which the (translated) pusher comes within ``clearance``
    is an interval, found by the separating-axis theorem on both polygons' edge normals; starting at
    α = 0 we step to the lower end of any interval that contains α until none does.

    With ``jacobian``, also the derivative of the start with respect to the poses, in closed form:
    α is the end of one interval, set by one separating axis n, one extreme vertex c of a body k
    and one extreme pusher vertex p (the envelope theorem covers the min / max over vertices):
    ``α = ((c − p − x_body)·n ± clearance) / (d·n)``. Translating body k moves it by ``n / (d·n)``,
    the pushed body by ``−n / (d·n)``; turning body k moves c and, when n is one of its own edge
    normals, n as well.

    Returns:
        ``(..., 2)`` pusher start positions (pusher orientation 0); with ``jacobian``, also
        ``(..., 2, 3 N)``: their derivative with respect to the poses ``state[..., :, :3]`` (flattened).

    Example:
        >>> import torch
        >>> from rtg.sim import Scene, Simulator, regular_polygon, rectangle
        >>> sim = Simulator(Scene([regular_polygon(12, 0.25, density=50.0), rectangle(1.0, 1.0)]))
        >>> s = torch.zeros(2, 6, dtype=torch.float64)
        >>> pusher_start(sim, s, torch.tensor(1), torch.tensor([1.0, 0.0])).tolist()  # -(0.5 + 0.25 + d̂)
        [-0.77, 0.0]
        >>> start, d_start = pusher_start(sim, s, torch.tensor(1), torch.tensor([1.0, 0.0]), jacobian=True)
        >>> d_start[0, 3:6].tolist()  # moving the box moves the start with it, along x
        [1.0, 0.0, 0.0]
    """
    clearance = sim.params.contact_distance if clearance is None else float(clearance)
    lead = state.shape[:-2]
    st = sim.tensors
    s = state.reshape(-1, sim.num_bodies, 6).to(sim.device, sim.dtype)
    d = direction.reshape(-1, 2).to(sim.device, sim.dtype)
    b = body.reshape(-1).to(sim.device)
    rows = torch.arange(s.shape[0], device=s.device)
    origin = s[rows, b, :2]  # (B, 2)
    pusher = st.vertices[0][st.vertex_mask[0]]  # (Vp, 2), orientation 0
    others = transform_points(st.vertices[1:], s[:, 1:, :3])  # (B, K, V, 2)
    mask = st.vertex_mask[1:]  # (K, V)
    pusher_axes = edge_normals(pusher, torch.ones(pusher.shape[0], dtype=torch.bool, device=pusher.device))
    axes = torch.cat([pusher_axes.expand(*others.shape[:2], -1, -1), edge_normals(others, mask)], -2)
    proj_p = torch.einsum("vd,bkad->bkav", pusher, axes)
    proj_o = torch.einsum("bkvd,bkad->bkav", others, axes)
    big = torch.finfo(s.dtype).max
    m = mask[None, :, None, :]
    o_low, o_high = torch.where(m, proj_o, big), torch.where(m, proj_o, -big)
    o_min, o_max, p_max, p_min = o_low.amin(-1), o_high.amax(-1), proj_p.amax(-1), proj_p.amin(-1)
    base = torch.einsum("bd,bkad->bka", origin, axes)
    dn = torch.einsum("bd,bkad->bka", d, axes)
    lo_num, hi_num = o_min - clearance - p_max - base, o_max + clearance - p_min - base
    safe = torch.where(dn.abs() > 1e-12, dn, torch.ones_like(dn))
    a1, a2 = lo_num / safe, hi_num / safe
    parallel_overlap = (lo_num < 0) & (hi_num > 0)
    inf = torch.full_like(a1, torch.inf)
    lo = torch.where(dn.abs() > 1e-12, torch.minimum(a1, a2), torch.where(parallel_overlap, -inf, inf))
    hi = torch.where(dn.abs() > 1e-12, torch.maximum(a1, a2), torch.where(parallel_overlap, inf, -inf))
    lo_by_axis, (lo, hi) = lo, (lo.amax(-1), hi.amin(-1))  # (B, K): α interval where the pusher is within clearance
    alpha = torch.zeros(s.shape[0], dtype=s.dtype, device=s.device)
    for _ in range(lo.shape[1] + 1):
        inside = (lo < alpha[:, None]) & (alpha[:, None] < hi)
        if not inside.any():
            break
        alpha = torch.where(inside.any(-1), torch.where(inside, lo, torch.inf).amin(-1), alpha)
    start = origin + alpha[:, None] * d
    if not jacobian:
        return start.reshape(*lead, 2)

    # the interval end α sits on: body k, axis a, and on that axis the extreme vertices of k and the pusher
    moved = alpha != 0
    k = torch.where(moved, (lo - alpha[:, None]).abs().argmin(-1), 0)
    a = lo_by_axis[rows, k].argmax(-1)
    n, dn_ = axes[rows, k, a], dn[rows, k, a]
    dn_ = torch.where(moved, dn_, 1.0)  # (the rows left at α = 0 have no binding axis: their dα is 0)
    low_end = dn_ > 0  # α = a1: the body's lowest projection against the pusher's highest
    v = torch.where(low_end, o_low[rows, k, a].argmin(-1), o_high[rows, k, a].argmax(-1))
    c = others[rows, k, v]
    p = pusher[torch.where(low_end, proj_p[rows, k, a].argmax(-1), proj_p[rows, k, a].argmin(-1))]
    x_k = s[rows, k + 1, :2]
    turn = lambda u: torch.stack([-u[..., 1], u[..., 0]], -1)  # noqa: E731  (d/dθ of a rotated vector)
    own_axis = (a >= pusher_axes.shape[0]).to(s.dtype)  # n is an edge normal of body k: it turns with it
    d_alpha_dtheta = ((turn(c - x_k) * n).sum(-1)
                      + own_axis * (((c - p - origin) * turn(n)).sum(-1) - alpha * (d * turn(n)).sum(-1))) / dn_
    d_alpha = s.new_zeros(s.shape[0], sim.num_bodies, 3)
    weight = moved.to(s.dtype)[:, None] / dn_[:, None]
    d_alpha[rows, k + 1, :2] += n * weight
    d_alpha[rows, b, :2] -= n * weight
    d_alpha[rows, k + 1, 2] += d_alpha_dtheta * moved.to(s.dtype)
    d_start = d[:, :, None] * d_alpha.flatten(1)[:, None, :]
    d_start[rows, 0, 3 * b] += 1.0  # start = x_body + α d
    d_start[rows, 1, 3 * b + 1] += 1.0
    return start.reshape(*lead, 2), d_start.reshape(*lead, 2, 3 * sim.num_bodies)


def pusher_start_compiled(sim: Simulator, state: torch.Tensor, body: torch.Tensor, direction: torch.Tensor,
                          clearance: float | None = None) -> torch.Tensor:
    """:func:`pusher_start`'s α rule in numba, without derivatives: for large CPU batches (the TD3 object
    actor places a push of every object of every state it sees), the same starts to round-off.

    Example:
        >>> import torch
        >>> from rtg.sim import Scene, Simulator, regular_polygon, rectangle
        >>> sim = Simulator(Scene([regular_polygon(12, 0.25, density=50.0), rectangle(1.0, 1.0)]))
        >>> s = torch.zeros(2, 6, dtype=torch.float64)
        >>> pusher_start_compiled(sim, s, torch.tensor(1), torch.tensor([1.0, 0.0])).tolist()
        [-0.77, 0.0]
    """
    clearance = sim.params.contact_distance if clearance is None else float(clearance)
    lead = state.shape[:-2]
    st = sim.tensors
    s = state.detach().reshape(-1, sim.num_bodies, 6).to("cpu", torch.float64)
    d = direction.detach().reshape(-1, 2).to("cpu", torch.float64)
    b = torch.as_tensor(body).expand(lead).reshape(-1).cpu()
    if d.shape[0] != s.shape[0]:
        raise ValueError(f"direction must have the state's leading shape {tuple(lead)}, got {tuple(direction.shape)}")
    pusher = st.vertices[0][st.vertex_mask[0]].cpu().double()
    pusher_axes = edge_normals(pusher, torch.ones(pusher.shape[0], dtype=torch.bool))
    verts, mask = st.vertices[1:].cpu().double(), st.vertex_mask[1:].cpu()
    alpha = _alpha_rule(s.numpy(), b.numpy(), d.numpy(), pusher.numpy(), pusher_axes.numpy(), verts.numpy(),
                        edge_normals(verts, mask).numpy(), mask.sum(-1).numpy(), clearance)
    start = s[torch.arange(s.shape[0]), b, :2] + torch.from_numpy(alpha)[:, None] * d
    return start.to(state.device, state.dtype).reshape(*lead, 2)


def object_starts(sim: Simulator, state: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """``(..., N - 1, 2)``: where a push of each object of ``state`` ``(..., N, 6)`` along its own
    ``direction`` ``(..., N - 1, 2)`` starts (:func:`pusher_start_compiled`, the α rule)."""
    n, lead = sim.num_bodies - 1, state.shape[:-2]
    return pusher_start_compiled(sim, state.unsqueeze(-3).expand(*lead, n, n + 1, 6),
                                 torch.arange(1, n + 1).expand(*lead, n), direction)


def aimed_body(sim: Simulator, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``(...)``: the body (1 = the first object) whose α-rule start along each continuous push's direction
    is nearest its start: the object that an object-relative push (the continuous RTG data's, the TD3
    object actor's) was aimed at.

    Example:
        >>> import torch
        >>> from rtg.sim import Scene, Simulator, regular_polygon, rectangle
        >>> sim = Simulator(Scene([regular_polygon(12, 0.25, density=50.0), rectangle(1.0, 1.0), rectangle(1.0, 1.0)]))
        >>> s = torch.zeros(3, 6, dtype=torch.float64); s[2, 0] = 3.0
        >>> aimed_body(sim, s, torch.tensor([2.23, 0.0, 1.0, 0.0], dtype=torch.float64)).item()
        2
    """
    toward = action[..., 2:] / action[..., 2:].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    starts = object_starts(sim, state, toward.unsqueeze(-2).expand(*toward.shape[:-1], sim.num_bodies - 1, 2))
    return (starts.to(action.dtype) - action[..., None, :2]).norm(dim=-1).argmin(-1) + 1


@nb.njit(cache=True)  # (serial: it runs between torch's multithreaded matrix products, not beside them)
def _alpha_rule(s, body, d, pusher, pusher_axes, verts, normals, counts, clearance):  # pragma: no cover (compiled)
    """Per row, :func:`pusher_start`'s α: each body's interval of α where the pusher (at ``x_body + α d``) is
    within ``clearance`` of it, by the separating axes of both polygons; from α = 0, the lower end of any
    interval that holds α, until none does."""
    rows, k_bodies, p_axes = s.shape[0], verts.shape[0], pusher_axes.shape[0]
    alpha = np.zeros(rows)
    lo, hi = np.empty(k_bodies), np.empty(k_bodies)
    for r in range(rows):
        ox, oy = s[r, body[r], 0], s[r, body[r], 1]
        dx, dy = d[r, 0], d[r, 1]
        for k in range(k_bodies):
            c, sn, tx, ty = math.cos(s[r, k + 1, 2]), math.sin(s[r, k + 1, 2]), s[r, k + 1, 0], s[r, k + 1, 1]
            low, high = -np.inf, np.inf
            for a in range(p_axes + counts[k]):
                if a < p_axes:
                    nx, ny = pusher_axes[a, 0], pusher_axes[a, 1]
                else:
                    bx, by = normals[k, a - p_axes, 0], normals[k, a - p_axes, 1]
                    nx, ny = c * bx - sn * by, sn * bx + c * by
                o_min, o_max = np.inf, -np.inf
                for v in range(counts[k]):
                    wx, wy = c * verts[k, v, 0] - sn * verts[k, v, 1] + tx, sn * verts[k, v, 0] + c * verts[k, v, 1] + ty
                    proj = wx * nx + wy * ny
                    o_min, o_max = min(o_min, proj), max(o_max, proj)
                p_min, p_max = np.inf, -np.inf
                for v in range(pusher.shape[0]):
                    proj = pusher[v, 0] * nx + pusher[v, 1] * ny
                    p_min, p_max = min(p_min, proj), max(p_max, proj)
                base, dn = ox * nx + oy * ny, dx * nx + dy * ny
                lo_num, hi_num = o_min - clearance - p_max - base, o_max + clearance - p_min - base
                if abs(dn) > 1e-12:
                    a1, a2 = lo_num / dn, hi_num / dn
                    low, high = max(low, min(a1, a2)), min(high, max(a1, a2))
                elif not (lo_num < 0 < hi_num):  # parallel to this axis and apart along it: never within reach
                    low, high = np.inf, -np.inf
            lo[k], hi[k] = low, high
        at = 0.0
        for _ in range(k_bodies + 1):
            lowest, inside = np.inf, False
            for k in range(k_bodies):
                if lo[k] < at < hi[k]:
                    inside, lowest = True, min(lowest, lo[k])
            if not inside:
                break
            at = lowest
        alpha[r] = at
    return alpha


def tracking_control(sim: Simulator, state: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Raw control ``(B, 3)`` that makes ``target (B, 3)`` the unobstructed next pusher pose.

    The force is ``∇`` of the pusher's own damping (and, in dynamic mode, inertia) at the target,
    inverted through the tanh bound and saturated at the bound.
    """
    prm, st = sim.params, sim.tensors
    p0 = state[:, :1, :3]
    pm = p0 - prm.dt * state[:, :1, 3:]
    tgt = target[:, None, :]
    force = damping(tgt, p0, st.mass[:1], st.moment[:1], prm.dt, prm.damping)[1]
    if prm.dynamic:
        force = force + inertia(tgt, p0, pm, st.mass[:1], st.moment[:1], prm.dt)[1]
    bound = force.new_tensor([prm.force_bound, prm.force_bound, prm.torque_bound])
    limit = math.tanh(_MAX_RAW)
    ratio = (force[:, 0] / bound).clamp(-limit, limit)
    return 0.5 * (torch.log1p(ratio) - torch.log1p(-ratio))  # atanh, by a formula whose value is the same in any batch


def drive_pusher(
    sim: Simulator,
    state: torch.Tensor,
    start: torch.Tensor,
    displacement: torch.Tensor,
    substeps: int = 10,
    backend: str = "auto",
) -> PushResult:
    """Place the pusher at ``start (..., 2)`` and drive it by ``displacement (..., 2)``.

    The continuous action (x, y, Δx, Δy) of the TD3 variant is exactly this call. Where the start
    overlaps a body the push is invalid: nothing is simulated and the state is returned unchanged
    (``valid`` False, ``converged`` False).

    ``backend``: ``"torch"`` runs :meth:`Simulator.step` per sub-step; ``"compiled"`` runs the same
    algorithm compiled with numba (:mod:`rtg.sim.fast_push`; quasi-static, float64, CPU, IPC
    barrier, exact Hessian), about 50× faster at batch 64; ``"auto"`` picks ``"compiled"`` where
    it applies.

    Example:
        >>> import torch
        >>> from rtg.sim import Scene, Simulator, regular_polygon, rectangle
        >>> sim = Simulator(Scene([regular_polygon(12, 0.25, density=50.0), rectangle(1.0, 1.0)]))
        >>> s = torch.zeros(2, 2, 6, dtype=torch.float64)
        >>> s[:, 0, 0] = -5.0                                      # pusher parked away
        >>> start = torch.tensor([[-1.0, 0.0], [0.0, 0.2]], dtype=torch.float64)   # 2nd is inside the box
        >>> out = drive_pusher(sim, s, start, torch.tensor([[1.5, 0.0], [1.5, 0.0]], dtype=torch.float64))
        >>> out.valid.tolist(), bool(out.state[0, 1, 0] > 0.5)
        ([True, False], True)
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if backend not in PUSH_BACKENDS:
        raise ValueError(f"backend must be one of {PUSH_BACKENDS}, got {backend!r}")
    compiled = compiled_applies(sim)
    if backend == "compiled" and not compiled:
        raise ValueError("backend 'compiled' needs a quasi_static float64 simulator on the CPU with the 'ipc' "
                         "barrier and NewtonOptions(hessian='exact')")
    state = torch.as_tensor(state).to(sim.device, sim.dtype)
    lead = state.shape[:-2]
    n = sim.num_bodies
    s = state.reshape(-1, n, 6).clone()
    start = start.reshape(-1, 2).to(s)
    disp = displacement.reshape(-1, 2).to(s)
    s[:, 0, :2], s[:, 0, 2:] = start, 0.0
    valid = ~pusher_overlaps(sim, s)
    rows = valid.nonzero(as_tuple=True)[0]
    iterations = torch.zeros(s.shape[0], dtype=torch.long, device=s.device)
    converged = torch.zeros(s.shape[0], dtype=torch.bool, device=s.device)
    if compiled and backend != "torch":
        out, poses, its, conv = drive_pusher_compiled(sim, s[rows].numpy(), start[rows].numpy(), disp[rows].numpy(),
                                                      substeps)
        x, poses = torch.from_numpy(out), torch.from_numpy(poses)
        iterations[rows], converged[rows] = torch.from_numpy(its), torch.from_numpy(conv)
    else:
        x, x_start, x_disp = s[rows], start[rows], disp[rows]
        converged[rows] = True
        zeros = torch.zeros_like(x_start[:, :1])
        poses = [x[..., :3]]
        for k in range(1, substeps + 1 if rows.numel() else 1):
            target = torch.cat([x_start + (k / substeps) * x_disp, zeros], -1)
            x, info = sim.step(x, tracking_control(sim, x, target), return_info=True)
            poses.append(x[..., :3])
            iterations[rows] += info.iterations
            converged[rows] &= info.converged
        poses = torch.stack(poses, 1) if rows.numel() else x.new_zeros(0, substeps + 1, n, 3)
        if sim.mode == "quasi_static":
            x = torch.cat([x[..., :3], torch.zeros_like(x[..., 3:])], -1)
    trajectory = state.reshape(-1, 1, n, 6)[..., :3].expand(-1, substeps + 1, n, 3).clone()
    trajectory[rows] = poses.to(trajectory)
    s = state.reshape(-1, n, 6).clone()
    s[rows] = x
    return PushResult(s.reshape(*lead, n, 6), start.reshape(*lead, 2), valid.reshape(lead),
                      iterations.reshape(lead), converged.reshape(lead),
                      trajectory.reshape(*lead, substeps + 1, n, 3))


def pusher_overlaps(sim: Simulator, s: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: whether the pusher (body 0) of each state ``(B, N, 6)`` overlaps another body."""
    st = sim.tensors
    world = sim.world_vertices(s)  # (B, N, V, 2)
    hit = polygons_overlap_compiled(world[:, :1].expand_as(world[:, 1:]), st.vertex_mask[0], world[:, 1:],
                                    st.vertex_mask[1:])
    return hit.any(-1)
