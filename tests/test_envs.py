"""Tests of the driving scenarios (sb3_uambrl/envs): paper Section V-A, V-B, V-D."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

import sb3_uambrl  # noqa: F401  (registers the ids)
from sb3_uambrl.envs import ENV_IDS, register_envs
from sb3_uambrl.envs.pedestrian import Pedestrian
from sb3_uambrl.envs.pi_controller import PIController
from sb3_uambrl.envs.semantic_view import GRAY
from sb3_uambrl.envs.traffic import TrafficCar

INFO_KEYS = {
    "crashed": bool,
    "success": bool,
    "physical": np.ndarray,
    "x_ego": float,
    "distance_to_target": float,
    "cost_colli": float,
    "cost_jerk": float,
    "cost_lane": float,
    "objective": float,
    "speed": float,
}
ZERO = np.zeros(1, dtype=np.float32)


def make(env_id: str = "uambrl/Urban-v0", **config):
    return gym.make(env_id, config=config) if config else gym.make(env_id)


def run(env, action, max_steps: int = 2000):
    """Step a constant action until the episode ends; return the list of (obs, r, term, trunc, info)."""
    out = []
    for _ in range(max_steps):
        out.append(env.step(np.asarray(action, dtype=np.float32)))
        if out[-1][2] or out[-1][3]:
            break
    return out


def test_register_idempotent_and_ids():
    register_envs()
    register_envs()
    for env_id in ENV_IDS:
        assert env_id in gym.registry


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_check_env(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, warn=False)
    env.close()


def test_check_env_image_only():
    env = gym.make("uambrl/Urban-v0", image_only=True)
    assert env.observation_space == gym.spaces.Box(0, 255, (1, 64, 64), np.uint8)
    check_env(env.unwrapped, warn=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1, 64, 64) and obs.dtype == np.uint8
    env2 = make("uambrl/Urban-v0", image_only=True)
    assert env2.observation_space.shape == (1, 64, 64)


def test_spaces_and_info_keys():
    env = make()
    assert env.action_space == gym.spaces.Box(-1, 1, (1,), np.float32)
    assert set(env.observation_space.spaces) == {"image", "physical"}
    assert env.observation_space["physical"].shape == (3,)
    obs, info = env.reset(seed=0)
    for _ in range(5):
        for key, typ in INFO_KEYS.items():
            assert isinstance(info[key], typ), (key, type(info[key]))
        assert info["physical"].dtype == np.float32 and info["physical"].shape == (3,)
        np.testing.assert_array_equal(info["physical"], obs["physical"])
        assert info["distance_to_target"] == pytest.approx(env.unwrapped.config["x_tar"] - info["x_ego"])
        assert info["objective"] == pytest.approx(
            0.04 * info["cost_colli"] + 0.0005 * info["cost_jerk"] + 0.005 * info["cost_lane"]
        )
        obs, reward, *_, info = env.step(ZERO)
        assert reward == pytest.approx(0.1 - info["objective"])  # eq. (24)


def test_pedestrians_move_stationary_cars_do_not():
    env = make()
    env.reset(seed=3)
    u = env.unwrapped
    peds = [v for v in u.road.vehicles if isinstance(v, Pedestrian)]
    cars = list(u.road.objects)
    assert len(peds) == 2 and len(cars) == 3
    p0 = [p.position.copy() for p in peds]
    c0 = [c.position.copy() for c in cars]
    for _ in range(30):
        env.step(ZERO)
    for p, start in zip(peds, p0):
        assert np.linalg.norm(p.position - start) > 0.3
        assert p.x_range[0] <= p.position[0] <= p.x_range[1]
        assert p.y_range[0] <= p.position[1] <= p.y_range[1]
    for c, start in zip(cars, c0):
        np.testing.assert_array_equal(c.position, start)
    # walking boxes span the whole road: pedestrians can block either lane
    g = u.geometry
    for p in peds:
        assert p.y_range[0] < g.y_left and p.y_range[1] > g.y_right


def test_collision_with_stationary_car_terminates():
    env = make(pedestrians=[])
    env.reset(seed=0)
    steps = run(env, ZERO)
    _, reward, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    assert info["crashed"] and not info["success"] and not info["off_road"]
    assert 30.0 < info["x_ego"] < 45.0  # the first stationary car is at x = 45 in the ego's lane
    assert info["cost_colli"] >= 1.0 and reward < -0.8


def test_collision_with_pedestrian_terminates():
    env = make(stationary_cars=[], pedestrians=[{"x": 30.0, "half_length": 0.5, "max_speed": 0.01}])
    env.reset(seed=0)
    u = env.unwrapped
    ped = next(v for v in u.road.vehicles if isinstance(v, Pedestrian))
    ped.position[1] = u.vehicle.position[1]  # put the slow pedestrian in the ego's lane
    _, _, terminated, _, info = run(env, ZERO)[-1]
    assert terminated and info["crashed"] and not info["off_road"]
    assert ped.crashed


@pytest.mark.parametrize("action, side", [(-1.0, +1.0), (1.0, -1.0)])
def test_leaving_the_road_terminates_and_sign_convention(action, side):
    env = make("uambrl/Straight-v0")
    env.reset(seed=0)
    steps = run(env, [action])
    _, reward, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    assert info["crashed"] and info["off_road"] and not info["success"]
    assert reward < -0.8
    # eq. (29): negative steers left; the physical state is positive to the left (Fig. 8)
    first_physical = steps[2][4]["physical"]
    assert np.sign(first_physical[0]) == side  # yaw
    assert np.sign(first_physical[2]) == side  # lateral velocity
    assert np.sign(info["physical"][1] - (-2.0)) == side  # lateral position vs the spawn (-2 m)


def test_actions_outside_the_box_are_clipped_and_nan_is_refused():
    """Gymnasium lets an env clip: 5.0 acts as 1.0 and -5.0 as -1.0; a NaN steering value raises."""
    from sb3_uambrl.envs.driving_env import UrbanDrivingEnv

    def first_steps(action: float):
        env = make("uambrl/Straight-v0")
        env.reset(seed=0)
        return run(env, [action], max_steps=3)

    for outside, edge in ((5.0, 1.0), (-5.0, -1.0)):
        for (obs, r, *_), (obs_edge, r_edge, *_) in zip(first_steps(outside), first_steps(edge)):
            np.testing.assert_array_equal(obs["physical"], obs_edge["physical"])
            np.testing.assert_array_equal(obs["image"], obs_edge["image"])
            assert r == r_edge
    env = make("uambrl/Straight-v0")
    env.reset(seed=0)
    for bad in ([np.nan], [np.inf], [0.1, 0.2]):
        with pytest.raises(ValueError, match="one finite steering value"):
            env.step(np.asarray(bad, dtype=np.float32))
    for doc in (UrbanDrivingEnv.__doc__, UrbanDrivingEnv.step.__doc__):  # the choice is documented where users look
        assert "clipped to [-1, 1]" in doc and "ValueError" in doc


def test_reaching_target_is_success():
    env = make("uambrl/Straight-v0", x_tar=30.0)
    env.reset(seed=0)
    steps = run(env, ZERO)
    _, _, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    assert info["success"] and not info["crashed"]
    assert info["x_ego"] >= 30.0 and info["distance_to_target"] <= 0.0
    assert all(not s[4]["success"] for s in steps[:-1])


def test_urban_target_reachable_by_lane_changes():
    """Scenario (a) without pedestrians: left, right, left lane changes reach x_tar."""
    env = make(pedestrians=[])
    env.reset(seed=0)
    u = env.unwrapped
    plan = [(0.0, 1), (30.0, 0), (70.0, 1), (110.0, 0)]  # (from x, lane): cars at 45 R, 85 L, 125 R
    lanes = []
    for _ in range(1000):
        x, y = u.vehicle.position
        lane = [lane for x0, lane in plan if x >= x0][-1]
        heading_ref = np.clip(0.25 * (u.geometry.lane_y(lane) - y), -0.35, 0.35)
        a = np.clip(2.0 * (heading_ref - u.vehicle.heading) / u.config["steering_max"], -1, 1)
        _, _, terminated, truncated, info = env.step(np.array([a], dtype=np.float32))
        lanes.append(u.geometry.nearest_lane(y))
        if terminated or truncated:
            break
    assert info["success"] and not info["crashed"]
    changes = np.diff(lanes)
    assert (changes < 0).sum() >= 2 and (changes > 0).sum() >= 1  # both directions


def test_pi_controller_holds_target_speed():
    pi = PIController(kp=2.0, ki=1.0, target_speed=8.0, dt=0.025)
    assert pi(5.0) > 0 > PIController(2.0, 1.0, 8.0, 0.025)(10.0)  # sign-corrected eq. (30)
    env = make("uambrl/Straight-v0", initial_speed=3.0, target_speed=10.0)
    env.reset(seed=0)
    speeds = [s[4]["speed"] for s in run(env, ZERO)]
    assert speeds[0] < 5.0
    settled = np.array(speeds[int(8.0 * 20) :])  # after 8 s
    assert len(settled) > 100
    assert np.all(np.abs(settled - 10.0) <= 0.05 * 10.0)


def test_pi_controller_gains_configurable():
    slow = make("uambrl/Straight-v0", initial_speed=0.0, kp=0.2, ki=0.0)
    fast = make("uambrl/Straight-v0", initial_speed=0.0, kp=3.0, ki=1.0)
    v = []
    for env in (slow, fast):
        env.reset(seed=0)
        v.append([s[4]["speed"] for s in run(env, ZERO, max_steps=40)][-1])
    assert v[0] < v[1]


def test_image_observation():
    env = make()
    obs, _ = env.reset(seed=0)
    for _ in range(30):  # the first stationary car (x = 45) comes into view
        obs, *_ = env.step(ZERO)
    img = obs["image"]
    assert img.shape == (1, 64, 64) and img.dtype == np.uint8
    assert img.std() > 10 and len(np.unique(img)) >= 5  # not blank
    assert len(set(GRAY.values())) == len(GRAY)  # each class has its own gray value
    assert set(np.unique(img)) <= set(GRAY.values())
    rows, cols = np.nonzero(img[0] == GRAY["ego"])
    assert rows.size > 20
    assert abs(cols.mean() - 31.5) <= 1.0  # bottom middle
    assert rows.min() > 40 and rows.max() >= 58
    vrows, vcols = np.nonzero(img[0] == GRAY["vehicle"])
    assert vrows.size > 10 and vrows.mean() < rows.min()  # the car ahead is drawn above the ego
    assert abs(vcols.mean() - cols.mean()) < 3  # same lane
    # the ego drives in the right lane: more road on its left than on its right
    road_cols = np.nonzero(np.isin(img[0], [GRAY["road"], GRAY["lane_marking"]]))[1]
    assert road_cols.mean() < cols.mean() - 2
    assert (img[0] == GRAY["off_road"]).any() and (img[0] == GRAY["boundary"]).any()


def test_pedestrian_drawn():
    env = make(stationary_cars=[], pedestrians=[{"x": 20.0, "half_length": 0.5, "max_speed": 0.01}])
    obs, _ = env.reset(seed=1)
    assert (obs["image"] == GRAY["pedestrian"]).sum() >= 2


def test_render_rgb_array():
    env = gym.make("uambrl/Urban-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 64 and frame.shape[1] > 64
    assert frame.std() > 10


def test_scenarios_differ():
    scenes = {}
    for env_id in ["uambrl/Urban-v0", "uambrl/UrbanShifted-v0", "uambrl/UrbanDense-v0"]:
        env = gym.make(env_id)
        env.reset(seed=0)
        u = env.unwrapped
        scenes[env_id] = (
            sorted(tuple(o.position.round(2)) for o in u.road.objects),
            sorted(p.x_range for p in u.road.vehicles if isinstance(p, Pedestrian)),
        )
        # the same spawn state in every scenario and episode (Fig. 9)
        np.testing.assert_array_equal(u.vehicle.position, [10.0, 4.0])
    a, b, c = scenes.values()
    assert a[0] != b[0] and a[1] != b[1]
    assert a[0] != c[0] and b[0] != c[0]
    assert len(c[0]) > len(a[0]) and len(c[1]) > len(a[1])  # (c) is denser
    dense = gym.make("uambrl/UrbanDense-v0")
    dense.reset(seed=0)
    mover = next(v for v in dense.unwrapped.road.vehicles if isinstance(v, TrafficCar))
    x0 = mover.position[0]
    for _ in range(20):
        dense.step(ZERO)
    assert mover.position[0] > x0 + 0.5  # moving traffic


def test_reward_sanity():
    env = make(pedestrians=[])
    env.reset(seed=0)
    crash_info = run(env, ZERO)[-1][4]
    # a lane offset without collision: drive between the two lanes of the straight road
    straight = make("uambrl/Straight-v0")
    straight.reset(seed=0)
    offsets = [s[4] for s in run(straight, [-0.1], max_steps=40)]
    worst = max(offsets, key=lambda i: i["cost_lane"])
    assert worst["cost_lane"] > 0.5 and not worst["crashed"]
    assert crash_info["objective"] > 20 * 0.02 * worst["cost_lane"]
    # centred straight driving on Straight-v0 earns a positive reward every step
    straight.reset(seed=0)
    rewards = [s[1] for s in run(straight, ZERO)]
    assert min(rewards) > 0.0


def test_jerk_cost():
    env = make("uambrl/Straight-v0")
    env.reset(seed=0)
    infos = [env.step(a)[4] for a in [ZERO, ZERO, np.array([0.5], np.float32), ZERO]]
    assert infos[0]["cost_jerk"] == pytest.approx(0.0, abs=1e-9)
    assert infos[2]["cost_jerk"] > 1.0  # a steering step changes the yaw rate abruptly


def test_zero_steering_on_straight_lasts_to_time_limit():
    env = make("uambrl/Straight-v0")
    env.reset(seed=0)
    steps = run(env, ZERO)
    assert len(steps) == int(env.unwrapped.config["duration"] * 20)
    assert steps[-1][3] and not any(s[2] for s in steps)
    assert not steps[-1][4]["crashed"]


@pytest.mark.parametrize(
    "config",
    [
        {"no_such_key": 1},
        {"steering_max": np.pi / 2 + 0.01},
        {"simulation_frequency": 0},
        {"policy_frequency": -20},
        {"simulation_frequency": 50},  # not a multiple of 20 Hz
        {"target_speed": 0.0},
        {"target_speed": -3.0},
        {"initial_speed": -1.0},
        {"ego_lane": 5},
        {"stationary_cars": [[40.0, 3]]},
        {"x_tar": 500.0},
        {"pedestrians": [{"y": 1.0}]},
    ],
)
def test_bad_config_raises(config):
    with pytest.raises(ValueError):
        gym.make("uambrl/Urban-v0", config=config)


@pytest.mark.filterwarnings("ignore:.*render_mode")
def test_bad_render_mode_raises():
    with pytest.raises(ValueError):
        _ = gym.make("uambrl/Urban-v0", render_mode="bogus").unwrapped


def test_bad_config_on_reset_raises():
    env = make()
    with pytest.raises(ValueError):
        env.reset(options={"config": {"steering_max": 3.0}})


def test_same_seed_same_observations():
    def rollout(seed: int):
        env = make()
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(40):
            obs, r, term, trunc, _ = env.step(rng.uniform(-0.3, 0.3, size=1).astype(np.float32))
            out.append(obs)
            if term or trunc:
                break
        return out

    a, b = rollout(7), rollout(7)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["physical"], y["physical"])
    env7, env8 = make(), make()
    env7.reset(seed=7)
    env8.reset(seed=8)
    p7 = [v.position for v in env7.unwrapped.road.vehicles if isinstance(v, Pedestrian)]
    p8 = [v.position for v in env8.unwrapped.road.vehicles if isinstance(v, Pedestrian)]
    assert not np.allclose(p7, p8)  # pedestrians are seeded by the env's RNG
