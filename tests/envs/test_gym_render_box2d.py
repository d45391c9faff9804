"""Gymnasium adapter, software rendering and the Box2D twin."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict

import rtg
from rtg.envs.render import GROUP_COLOURS

f64 = torch.float64


@pytest.mark.parametrize("env_id", ["rtg/Gathering-v0", "rtg/Sorting-v0", "rtg/ArtManip-v0",
                                    "rtg/Gathering-continuous-v0"])
def test_gymnasium_checker(env_id):
    check_env(gymnasium.make(env_id).unwrapped, skip_render_check=False)


def test_gymnasium_reset_to_state_success_and_render():
    env = gymnasium.make("rtg:rtg/Sorting-v0", render_mode="rgb_array")
    goal = env.unwrapped.env.task.sample_goal_states(1, torch.Generator().manual_seed(0))[0]
    _, info = env.reset(seed=3, options={"state": goal.numpy()})
    assert info["is_success"] and np.array_equal(info["state"], goal.numpy())
    _, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward == float(info["is_success"]) and terminated == info["is_success"] and not truncated
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"start": goal.numpy()})


def test_gymnasium_refuses_a_fractional_action_and_a_step_after_the_episode_ended():
    env = gymnasium.make("rtg/Gathering-v0", horizon=1).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must lie in Discrete"):
        env.step(3.7)
    *_, terminated, truncated, _ = env.step(np.int64(3))
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(3)
    env.reset()
    env.step(3)


def test_render_draws_goal_regions_and_objects_in_their_colours():
    env = rtg.make_env("sorting")
    task = env.task
    state = task.sample_initial_states(1, torch.Generator().manual_seed(1))[0]
    img = rtg.envs.render_state(task, state, size=240, extent=6.0)
    px = lambda x, y: img[int((6.0 - y) / 12 * 240), int((x + 6.0) / 12 * 240)]
    # an object's centre pixel is its group colour (unless a digit is drawn there: check next to it)
    k = 2
    x, y = state[k, :2].tolist()
    colour = GROUP_COLOURS[task.labels[k - 1]]
    assert np.abs(px(x + 0.25, y).astype(float) - colour).max() < 40 or np.abs(
        px(x - 0.25, y).astype(float) - colour).max() < 40
    # far corner: background
    assert (img[2, 2] > 230).all()


def test_box2d_twin_matches_native_on_a_centred_push():
    pytest.importorskip("Box2D")
    tol = 0.1  # Box2D has no barrier gap and integrates with velocities: about 5% of the stride
    results = {}
    for backend in ("native", "box2d", "box2d-viscous"):
        env = rtg.make_env("gathering", num_envs=4, seed=0, backend=backend)
        s = env.task.sample_initial_states(4, torch.Generator().manual_seed(0))
        s[:, 2:, :2] += 40.0  # only object 1 (the square) nearby
        s[:, 1, :3] = torch.tensor([0.0, 0.0, 0.0], dtype=f64)
        td = env.reset(TensorDict({"state": s}, [4]), set_state=True)
        td["action"] = torch.tensor([0, 2, 4, 6])  # object 1 through each face centre
        results[backend] = env.step(td)["next"]
    a = results["native"]["object_displacement"][:, 0]
    for twin in ("box2d", "box2d-viscous"):  # (Coulomb or viscous table friction: a lone square slides alike)
        b = results[twin]["object_displacement"][:, 0]
        assert (a > 1.8).all() and (b - a).abs().max() < tol, (twin, a, b)
        assert results[twin]["observation"].shape == results["native"]["observation"].shape
    assert not torch.equal(results["box2d"]["state"], results["box2d-viscous"]["state"])
