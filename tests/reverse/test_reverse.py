"""The reverse simulator: constraints against the forward simulator, finite differences, replay."""

import pytest
import torch
from tensordict import TensorDict

import rtg
from rtg.envs import decode_discrete
from rtg.envs.dynamics import NativeDynamics
from rtg.reverse import STATUS, PushModel, PushTrajectory, ReverseSimulator, SQPOptions
from rtg.reverse.sqp import StagedProblem, solve_sqp
from rtg.search import GAP_TOLERANCE
from rtg.sim import Simulator, pusher_start
from rtg.sim.push import tracking_control
from rtg.sim.placement import PARKED
from tests.reverse.pushes import chain_pushes

f64 = torch.float64


def _isolated_push(physics=None, action=0, seed=1):
    """A state with object 1 far from the others, and the push of object 1 from it."""
    env = rtg.make_env("gathering", num_envs=1, seed=0, physics=physics or {})
    s0 = env.task.sample_initial_states(1, torch.Generator().manual_seed(seed))
    s0[:, 2:, 0] += 20.0
    td = env.reset(TensorDict({"state": s0}, [1]), set_state=True)
    td["action"] = torch.tensor([action])
    return env, s0, env.step(td)["next", "state"]


def _replay_gap(env, problem, v, states, body, angle):
    """Replay gap and push validity of the predecessors at the first stage of ``v`` (pusher parked)."""
    prev = torch.zeros_like(states)
    prev[:, :, :3] = problem.poses(v)[:, 0]
    prev[:, 0, :2] = torch.tensor(PARKED, dtype=f64)
    replayed, valid = env.dynamics.discrete(prev, body, angle)
    return (replayed[:, 1:, :2] - states[:, 1:, :2]).norm(dim=-1).mean(-1), valid, prev


def _forward_trajectory(env, s0, action, backend="auto"):
    """Sub-step poses of the forward push (torch backend), in the reverse problem's layout."""
    sim = env.sim
    body, angle = decode_discrete(torch.tensor([action]), 6)
    d = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start = pusher_start(sim, s0, body, d)
    x = s0.clone()
    x[:, 0, :2], x[:, 0, 2:] = start, 0.0
    poses = [x[:, :, :3]]
    for k in range(1, 11):
        target = torch.cat([start + (k / 10) * 2.0 * d, torch.zeros(1, 1, dtype=f64)], -1)
        x = sim.step(x, tracking_control(sim, x, target))
        poses.append(x[:, :, :3])
    end = torch.cat([x[..., :3], torch.zeros_like(x[..., :3])], -1)
    problem = PushTrajectory(sim, end, 2.0 * d, 10, body=body, backend=backend)
    return problem, problem.pack(torch.stack(poses, 1), start)


def test_a_forward_push_satisfies_the_reverse_constraints():
    env, s0, _ = _isolated_push()
    for backend in ("torch", "compiled"):
        problem, v = _forward_trajectory(env, s0, 0, backend)
        c = problem.constraints(v, torch.arange(1))
        assert c.abs().max() < 1e-6  # the forward Newton tolerance


def test_compiled_constraints_equal_the_torch_reference():
    env = rtg.make_env("sorting", num_envs=1, seed=0)
    goal = env.task.sample_goal_states(1, torch.Generator().manual_seed(3))
    states, actions = goal.expand(48, -1, -1).clone(), torch.arange(48)
    body, angle = decode_discrete(actions, 6)
    d = 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    torch_p, compiled_p = (PushTrajectory(env.sim, states, d, 10, body=body, backend=b) for b in ("torch", "compiled"))
    v, _, _ = ReverseSimulator(env).guess(torch_p, states, body)
    v = v + 1e-3 * torch.randn(v.shape, generator=torch.Generator().manual_seed(0), dtype=f64) * ~torch_p.pinned
    idx = torch.arange(48)
    ok = torch_p.valid(v, idx)
    assert ok.sum() > 10 and torch.equal(ok, compiled_p.valid(v, idx))
    a, b = torch_p.jacobians(v[ok], idx[ok]), compiled_p.jacobians(v[ok], idx[ok])
    scale = a.value.abs().max()
    assert (a.value - b.value).abs().max() <= 1e-12 * scale
    assert (a.own - b.own).abs().max() <= 1e-12 * a.own.abs().max()
    # the previous poses' Jacobians: friction's is taken by central differences on the compiled path (1e-5 here)
    assert (a.previous - b.previous).abs().max() <= 1e-4 * a.previous.abs().max()


def test_stage_jacobians_match_finite_differences():
    for physics in ({"friction": 0.0}, {}):
        env, s0, _ = _isolated_push(physics=physics)
        for backend in ("torch", "compiled"):
            problem, v = _forward_trajectory(env, s0, 0, backend)
            idx = torch.arange(1)
            jac = problem.jacobians(v, idx)
            tol = 1e-5 * max(jac.own.abs().max(), jac.previous.abs().max())
            eps = 1e-6
            for k, j in [(0, 3), (0, 5), (3, 0), (3, 1), (3, 4), (5, 3 * 7), (9, 1)]:
                vp, vm = v.clone(), v.clone()
                vp[0, k, j] += eps
                vm[0, k, j] -= eps
                fd = (problem.constraints(vp, idx) - problem.constraints(vm, idx)) / (2 * eps)
                assert torch.allclose(fd[0, k], jac.own[0, k, :, j], rtol=1e-4, atol=tol), (physics, backend, k, j)
                # at k = 0 the pusher sits exactly at d̂: friction stencils switch on there (a kink)
                if k < 10 and (k > 0 or physics):
                    assert torch.allclose(fd[0, k + 1], jac.previous[0, k, :, j], rtol=1e-4, atol=tol), (
                        physics, backend, k, j)


def test_reversing_a_forward_push_recovers_a_predecessor_that_replays_exactly():
    # isolated pushes of object 1 (the unit square) from five start poses, reversed in one batch; the solver is
    # local, so with contact friction one of the five (seed 1: the shot's start angle settles on a wrong branch)
    # is missed
    for physics, backend, least in (({"friction": 0.0}, "torch", 5), ({"friction": 0.0}, "compiled", 5),
                                    ({}, "torch", 4), ({}, "compiled", 4)):
        env = rtg.make_env("gathering", num_envs=5, seed=0, physics=physics)
        pushed = torch.cat([_isolated_push(physics, seed=seed)[2] for seed in range(1, 6)])
        out = ReverseSimulator(env, backend=backend).reverse(pushed, torch.zeros(5, dtype=torch.long))
        ok = out["converged"]
        assert int(ok.sum()) >= least, (physics, backend, ok.tolist())
        assert all(STATUS[int(k)] == "converged" for k in out["status"][ok])
        assert (out["constraint_violation"][ok] <= 1e-9).all()
        assert (out["gap"][ok] < 1e-6).all()  # (not necessarily s0: a push can have several predecessors)
        # the replayed transition is env.step from prev_state, bit for bit
        replay = rtg.make_env("gathering", num_envs=int(ok.sum()), seed=0, physics=physics)
        td = replay.reset(TensorDict({"state": out["prev_state"][ok]}, [replay.num_envs]), set_state=True)
        td["action"] = torch.zeros(replay.num_envs, dtype=torch.long)
        assert torch.equal(replay.step(td)["next", "state"], out["replayed_state"][ok])


def test_a_sampled_push_is_reversed_as_the_discrete_push_and_its_action_replays_exactly():
    # the α-rule push of a discrete action is the continuous sampled push of the same displacement
    env, s0, s1 = _isolated_push(action=5, seed=3)  # object 1 pushed along 5π/4
    cont = rtg.make_env("gathering", num_envs=1, seed=0, action_mode="continuous")
    rs = ReverseSimulator(cont)
    _, angle = decode_discrete(torch.tensor([5]), 6)
    disp = 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    out = rs.reverse_pushes(s1, torch.tensor([1]), disp)
    discrete = ReverseSimulator(env).reverse(s1, torch.tensor([5]))
    assert bool(out["converged"][0]) and bool(discrete["converged"][0])
    assert torch.allclose(out["prev_state"], discrete["prev_state"], atol=1e-9)
    assert float(out["gap"][0]) < 1e-6
    td = cont.reset(TensorDict({"state": out["prev_state"]}, [1]), set_state=True)
    td["action"] = out["action"]
    assert torch.equal(cont.step(td)["next", "state"], out["replayed_state"])
    # oblique pushes of other lengths in free space, 3 displacements × 5 start poses in one call; the solver is
    # local, and 10 of the 15 converge (the misses are pushes that turn the square by 0.3-0.5 rad)
    disp = torch.tensor([[0.9, -0.7], [1.5, 0.3], [-1.0, 1.2]], dtype=f64).repeat_interleave(5, 0)
    s0 = torch.cat([_isolated_push(seed=seed)[1] for seed in range(1, 6)]).repeat(3, 1, 1)
    stepper = rtg.make_env("gathering", num_envs=15, seed=0, action_mode="continuous")
    td = stepper.reset(TensorDict({"state": s0}, [15]), set_state=True)
    start = pusher_start(stepper.sim, s0, torch.ones(15, dtype=torch.long), disp / disp.norm(dim=-1, keepdim=True))
    td["action"] = torch.cat([start, disp], -1).float()
    out = ReverseSimulator(stepper).reverse_pushes(stepper.step(td)["next", "state"], torch.ones(15, dtype=torch.long),
                                                   disp)
    assert int(out["converged"].sum()) >= 9 and (out["gap"][out["converged"]] < 1e-6).all()
    assert not stepper.task.overlaps(out["prev_state"]).any()


def test_reverse_pushes_names_bad_arguments():
    cont = rtg.make_env("gathering", num_envs=1, seed=0, action_mode="continuous")
    s = cont.task.sample_goal_states(1)
    rs = ReverseSimulator(cont)
    for body, disp, match in ((0, [1.0, 0.0], "body"), (1, [2.5, 0.0], "displacement"),
                              (1, [0.0, 0.0], "displacement")):
        with pytest.raises(ValueError, match=match):
            rs.reverse_pushes(s, torch.tensor([body]), torch.tensor([disp]))
    with pytest.raises(ValueError, match="continuous-action env"):
        ReverseSimulator(rtg.make_env("gathering", seed=0)).reverse_pushes(s, torch.tensor([1]), torch.tensor([[1.0, 0.0]]))


def test_reverse_names_mismatched_empty_and_nan_input():
    env = rtg.make_env("gathering", num_envs=1, seed=0)
    rs = ReverseSimulator(env)
    s = env.task.sample_goal_states(2, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"action of shape \(3,\) does not match the states' batch: expected \(2,\)"):
        rs.reverse(s, torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match="state holds no states"):
        rs.reverse(s[:0], torch.zeros(0, dtype=torch.long))
    s[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="state must be finite"):
        rs.reverse(s, torch.tensor([1, 2]))


def test_an_object_boxed_in_behind_is_infeasible_and_never_overlaps():
    env = rtg.make_env("gathering", num_envs=1, seed=0)
    s = env.task.sample_initial_states(1, torch.Generator().manual_seed(2))
    s[:, 3:, 0] += 30.0
    s[:, 1, :3] = torch.tensor([0.0, 0.0, 0.0], dtype=f64)  # the unit square
    s[:, 2, :3] = torch.tensor([-1.06, 0.0, 0.0], dtype=f64)  # the disk, right behind it along -x
    out = ReverseSimulator(env).reverse(s, torch.tensor([0]))  # object 1 pushed along +x
    assert STATUS[int(out["status"][0])] == "infeasible" and not bool(out["converged"][0])
    assert not env.task.overlaps(out["prev_state"]).any() and torch.isfinite(out["prev_state"]).all()


def test_batched_candidates_equal_one_by_one_and_thomas_equals_cyclic():
    env = rtg.make_env("gathering", num_envs=1, seed=0, physics={"friction": 0.0})
    goal = env.task.sample_goal_states(1, torch.Generator().manual_seed(0))
    actions = torch.tensor([1, 2, 20])
    states = goal.expand(3, -1, -1).clone()
    rs = ReverseSimulator(env, SQPOptions(max_iterations=40))
    batched = rs.reverse(states, actions)
    for k in range(3):
        one = rs.reverse(states[k:k + 1], actions[k:k + 1])
        assert one["status"][0] == batched["status"][k]
        assert torch.allclose(one["prev_state"][0], batched["prev_state"][k], atol=1e-8)
    cyclic = ReverseSimulator(env, SQPOptions(max_iterations=40, method="cyclic")).reverse(states, actions)
    assert torch.equal(cyclic["status"], batched["status"])
    assert torch.allclose(cyclic["prev_state"], batched["prev_state"], atol=1e-6)



def test_a_saddle_of_the_step_potential_is_not_a_converged_predecessor():
    # Goal seed 3 of Gathering: actions 36 and 47 (flat faces pushed head-on) satisfy every constraint,
    # but at an unstable equilibrium that the forward push leaves, so their replay lands elsewhere.
    env = rtg.make_env("gathering", num_envs=1, seed=0)
    goal = env.task.sample_goal_states(1, torch.Generator().manual_seed(3))
    states, actions = goal.expand(48, -1, -1).clone(), torch.arange(48)
    out = ReverseSimulator(env).reverse(states, actions)
    saddle = out["status"] == STATUS.index("saddle")
    assert saddle.nonzero().squeeze(-1).tolist() == [36, 47] and not out["converged"][saddle].any()
    assert out["converged"].any() and (out["gap"][out["converged"]] < 1e-6).all()
    # the saddle trajectory itself (an SQP capped at its converged iterate) replays elsewhere, so the
    # initial guess, which replays closer, is what comes back
    rs = ReverseSimulator(env)
    body, angle = decode_discrete(actions[saddle], 6)
    problem = PushTrajectory(env.sim, states[saddle], 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], -1),
                             rs.substeps, body=body)
    v0, _, _ = rs.guess(problem, states[saddle], body)
    staged = StagedProblem(problem.jacobians, problem.constraints, problem.valid, rs.objective_gradient(problem),
                           problem.pinned, problem.rows)
    v = solve_sqp(staged, v0, rs.options).v
    assert (problem.constraints(v, torch.arange(2)).abs().amax((-1, -2)) <= 1e-9).all()
    saddle_gap, _, _ = _replay_gap(env, problem, v, states[saddle], body, angle)
    assert (saddle_gap > GAP_TOLERANCE).all() and (out["gap"][saddle] < saddle_gap).all()


def test_a_failed_sqp_returns_whichever_of_its_iterate_and_its_guess_replays_closer():
    env = rtg.make_env("gathering", num_envs=1, seed=0)
    goal = env.task.sample_goal_states(1, torch.Generator().manual_seed(0))
    states, actions = goal.expand(48, -1, -1).clone(), torch.arange(48)
    rs = ReverseSimulator(env, SQPOptions(max_iterations=3))  # capped: most candidates stop unconverged
    out = rs.reverse(states, actions)
    body, angle = decode_discrete(actions, 6)
    problem = PushTrajectory(env.sim, states, 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], -1),
                             rs.substeps, body=body)
    v0, plausible, _ = rs.guess(problem, states, body)
    guess_gap, valid, prev = _replay_gap(env, problem, v0, states, body, angle)
    failed = plausible & valid & ~out["converged"]
    assert failed.sum() >= 10
    assert (out["gap"][failed] <= guess_gap[failed] + 1e-12).all()
    took_guess = (out["prev_state"] - prev).abs().amax((-1, -2)) == 0
    assert (took_guess & failed).any() and (~took_guess & failed).any()
    # what comes back is still a true transition: env.step from prev_state gives replayed_state
    again, _ = env.dynamics.discrete(out["prev_state"], body, angle)
    assert torch.equal(again, out["replayed_state"])


def test_a_nearly_feasible_start_converges_at_once():
    # the damping starts at ρ <= ‖E‖: a larger ρ biases the damped step towards E ≈ −ρA⁻ᵀg, which
    # a start this close (what an exact shooting guess gives) would be pushed up to and stall at
    env, s0, _ = _isolated_push({"friction": 0.0})
    problem, v = _forward_trajectory(env, s0, 0)
    rs = ReverseSimulator(env)
    staged = StagedProblem(problem.jacobians, problem.constraints, problem.valid, rs.objective_gradient(problem),
                           problem.pinned, problem.rows)
    start = v + 1e-7 * torch.randn(v.shape, generator=torch.Generator().manual_seed(0), dtype=f64) * ~problem.pinned
    result = solve_sqp(staged, start, SQPOptions())
    assert STATUS[int(result.status[0])] == "converged" and int(result.iterations[0]) <= 3


def test_chain_predecessors_close_their_hinges_and_rows_match_finite_differences():
    env, s0, s1, problem, v, _ = chain_pushes(count=3)
    joints = env.sim.scene.joint_bodies.shape[0]
    assert problem.rows[0].sum() == 5 + 2 * joints and problem.precondition
    assert (~problem.pinned[-1]).sum() == 5 + 2 * joints  # the pusher, q, and the hinges' stretch
    value = problem.constraints(v, torch.arange(3))[:, 0, 5:5 + 2 * joints]
    assert value.abs().max() < 1e-12  # p(s0) chains are closed
    raw = PushTrajectory(env.sim, s1, problem.displacement, problem.h, body=problem.body, precondition=False)
    opened = v.clone()
    opened[:, 0, 3:6] += torch.tensor([0.3, -0.2, 0.1], dtype=f64)  # link 1 pulled off its hinge at p_0
    jac = raw.jacobians(opened, torch.arange(3))
    direction = torch.randn(opened.shape, generator=torch.Generator().manual_seed(0), dtype=f64) * ~raw.pinned
    eps = 1e-6
    fd = (raw.constraints(opened + eps * direction, torch.arange(3))
          - raw.constraints(opened - eps * direction, torch.arange(3)))[:, 0] / (2 * eps)
    assert torch.allclose(fd, torch.einsum("bij,bj->bi", jac.own[:, 0], direction[:, 0]), atol=1e-7)
    assert jac.value[:, 0, 5:7].abs().max() > 0.1  # the opened hinge shows in the closure rows


def test_chain_pushes_are_recovered_from_a_perturbed_trajectory_with_closed_hinges():
    # measured: 15 of 16 converge (3 of 16 with force rows and the Eq. 6 term, which stall at the stiff
    # hinges' floor); the converged predecessors are the pushes' true start states
    env, s0, s1, problem, v, forward_converged = chain_pushes()
    rs = ReverseSimulator(env)
    assert rs.objective_weight == 0.0
    staged = StagedProblem(problem.jacobians, problem.constraints, problem.valid, rs.objective_gradient(problem),
                           problem.pinned, problem.rows)
    noise = torch.randn(v.shape, generator=torch.Generator().manual_seed(0), dtype=f64) * ~problem.pinned
    result = solve_sqp(staged, v + 1e-4 * noise, SQPOptions())
    converged = result.status == STATUS.index("converged")
    assert int(converged.sum()) >= 12
    p0 = problem.poses(result.v)[converged, 0]
    prev = torch.cat([p0, torch.zeros_like(p0)], -1)
    exact = forward_converged[converged]  # (two forward pushes stop at their Newton cap: no exact start to find)
    assert (p0[exact, 1:] - s0[converged][exact, 1:, :3]).abs().max() < 1e-4  # measured 4e-6
    assert env.task.hinge_separation(prev).max() < 1e-8 and env.task.admissible(prev).all()


def test_a_torn_chain_is_not_an_admissible_state():
    env = rtg.make_env("artmanip", num_envs=2, seed=0)
    goal = env.task.sample_goal_states(2, torch.Generator().manual_seed(0))
    torn = goal.clone()
    torn[1, 3, :2] += 0.2  # the middle link pulled off both its hinges
    assert env.task.admissible(goal).all() and env.task.admissible(torn).tolist() == [True, False]
    assert env.task.hinge_separation(goal).max() < 1e-12
    with pytest.raises(ValueError, match="hinges are open"):
        env.reset(TensorDict({"state": torn}, [2]), set_state=True)


def test_the_shooting_guess_of_a_push_in_free_space_is_the_forward_push():
    # object 1 (the unit square) turns while it is pushed; shooting again from the corrected start
    # angle lands on the given end pose, so the guess satisfies every constraint of the push
    env, s0, s1 = _isolated_push(action=2, seed=4)
    assert (s1[0, 1, 2] - s0[0, 1, 2]).abs() > 1e-3  # the push turns it
    misses = {}
    for rounds in (1, 8):
        rs = ReverseSimulator(env, settle=rounds)
        body, angle = decode_discrete(torch.tensor([2]), 6)
        disp = 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        problem = PushTrajectory(env.sim, s1, disp, rs.substeps, body=body)
        v, plausible, _ = rs.guess(problem, s1, body)
        assert bool(plausible[0])
        misses[rounds] = float(problem.constraints(v, torch.arange(1)).abs().max())
    assert misses[8] <= 1e-5 < 1.0 < misses[1]  # 1e-5: the forward push's own Newton tolerance


def test_a_push_model_built_from_the_physics_alone_reverses_as_the_env_does():
    env = rtg.make_env("gathering", num_envs=1, seed=0)
    model = PushModel(NativeDynamics(Simulator(env.task.scene), env.push_stride, env.dynamics.substeps),
                      env.task.admissible)  # no env: a simulator, its push and what a state may be
    goal = env.task.sample_goal_states(2, torch.Generator().manual_seed(3))
    action = torch.tensor([4, 17])
    from_env, from_model = ReverseSimulator(env).reverse(goal, action), ReverseSimulator(model).reverse(goal, action)
    for key in ("prev_state", "replayed_state", "gap", "status", "converged"):
        assert torch.equal(from_env[key], from_model[key]), key
    with pytest.raises(ValueError, match="action_box"):
        PushModel(model.dynamics, env.task.admissible, action_mode="continuous")
    with pytest.raises(TypeError, match="PushModel or an rtg PushEnv"):
        ReverseSimulator(env.sim)
