"""The virtual crash rule of the driving YAMLs: the ego's footprint at its predicted pose against the start
frame (sb3_uambrl/envs/footprint_crash.py)."""

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import sb3_uambrl  # noqa: F401
from benchmarks.termination_detection import main as termination_detection_main
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.envs.footprint_crash import FootprintCrash
from sb3_uambrl.envs.semantic_crash import semantic_crash
from sb3_uambrl.envs.semantic_view import GRAY
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, make_training_env, yaml_hyperparams
from sb3_uambrl.uambrl.rollouts import generate_rollouts

# the scenarios' view: 2.5 px/m, ego centre at column 31.5, row 53.5; 1 px forward per step; 5 m x 2 m ego
RULE = gym.make("uambrl/Urban-v0").unwrapped.footprint_crash()


def frame_with(cars: list[tuple[slice, slice]], ego: bool = True) -> th.Tensor:
    """A (1, 1, 64, 64) road frame with vehicle pixels at ``(rows, cols)`` blocks and the ego at its place."""
    frame = np.full((64, 64), GRAY["road"], dtype=np.uint8)
    for rows, cols in cars:
        frame[rows, cols] = GRAY["vehicle"]
    if ego:  # pixel centres inside the 12.5 x 5 px box around (31.5, 53.5)
        frame[48:60, 29:35] = GRAY["ego"]
    return th.as_tensor(frame)[None, None]


def state(frame: th.Tensor, yaw: float = 0.0, lateral: float = 0.0) -> dict[str, th.Tensor]:
    return {"image": frame, "physical": th.tensor([[yaw, lateral, 0.0]])}


def crashes(frame: th.Tensor, yaw: float = 0.0, lateral: float = 0.0, steps: int = 1) -> bool:
    start = state(frame)
    return bool(RULE(start, None, state(frame, yaw, lateral), start=start, steps=steps)[0])


def footprint_agent(env, **settings) -> UAMBRLSAC:
    """A small agent with the driving YAML's model and rule on ``env``."""
    model_settings = {"termination_fn": "footprint_crash", "virtual_image": "ego_motion", "model_kwargs": {"image_head": False}}
    return UAMBRLSAC("CnnPolicy", env, ensemble_size=2, **model_settings, **settings)


def model_rollouts(model: UAMBRLSAC, starts: dict, truncation=None):
    """The agent's virtual rollouts from ``starts``, as its injections run them (``truncation``: another horizon rule)."""
    return generate_rollouts(
        model.ensemble,
        starts,
        model._rollout_action,
        truncation or model._truncation,
        model.model_noise_std,
        model._observation_bounds,
        model.termination_fn,
        frames=model.virtual_frames,
    )


def test_the_env_gives_its_geometry():
    assert RULE == FootprintCrash(2.5, (31.5, 53.5), 0.4, 5.0, 2.0, 4.0, -4.0)


def test_a_car_beside_the_ego_under_a_pixel_away_is_no_crash_where_pixel_adjacency_sees_one():
    beside = frame_with([(slice(48, 60), slice(35, 38))])  # the column next to the ego's: a 0.5 px gap to its box
    assert not crashes(beside)
    assert semantic_crash(None, None, beside)[0]  # the frame rule reads the adjacent pixel as a contact


def test_a_car_one_pixel_clear_ahead_is_no_crash_and_an_overlap_is():
    # after one step the ego's front edge is at row 53.5 - 6.25 - 1 = 46.25
    assert not crashes(frame_with([(slice(30, 45), slice(29, 35))]))  # its nearest row, 44, ends at 44.5: 1.75 px clear
    assert crashes(frame_with([(slice(30, 47), slice(29, 35))]))  # its row 46 covers 45.5-46.5: overlap
    assert not crashes(frame_with([(slice(30, 46), slice(29, 35))]), steps=0)  # standing still it is clear
    assert not crashes(frame_with([(slice(30, 45), slice(29, 35))]), steps=2)  # front edge at 45.25
    assert crashes(frame_with([(slice(30, 45), slice(29, 35))]), steps=3)  # at 44.25: on the car


def test_a_lane_change_heading_swings_the_front_corner_into_a_car():
    beside_front = frame_with([(slice(44, 50), slice(25, 28))])  # front-left, 1.5 px left of the straight box
    assert not crashes(beside_front)
    assert crashes(beside_front, yaw=0.3)  # turned 0.3 rad left: the front-left corner reaches (27.3, 47.3)
    assert not crashes(beside_front, yaw=-0.3)  # turned right it swings away


def test_the_road_edges_follow_the_box_corners():
    road = frame_with([])
    assert not crashes(road, lateral=2.9)  # left edge at 4.0 m, half width 1.0 m
    assert crashes(road, lateral=3.1)
    assert crashes(road, yaw=0.3, lateral=2.9)  # turned, the corners reach 1.69 m sideways
    assert crashes(road, lateral=-3.1) and not crashes(road, lateral=-2.9)


def test_it_agrees_with_the_simulator_on_a_random_drive():
    env = gym.make("uambrl/Urban-v0")
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    agree = crashes_seen = 0
    for _ in range(400):
        next_obs, _, terminated, truncated, info = env.step(np.array([np.clip(rng.normal(), -1, 1)], np.float32))
        start = {key: th.as_tensor(value)[None] for key, value in obs.items()}
        following = {key: th.as_tensor(value)[None] for key, value in next_obs.items()}
        agree += bool(RULE(start, None, following)[0]) == info["crashed"]
        crashes_seen += info["crashed"]
        obs = env.reset()[0] if terminated or truncated else next_obs
    assert crashes_seen >= 3 and agree >= 398


def test_a_termination_fn_named_by_an_env_method_is_read_from_the_env_and_saved(tmp_path):
    model = footprint_agent("uambrl/Urban-v0", buffer_size=100, learning_starts=10, batch_size=8)
    assert model.termination_fn == RULE
    path = tmp_path / "agent.zip"
    model.save(path)
    assert UAMBRLSAC.load(path).termination_fn == RULE  # no env: the saved rule
    assert UAMBRLSAC.load(path, env=model.env, termination_fn="footprint_crash").termination_fn == RULE  # rl-zoo3's -i
    with pytest.raises(ValueError, match="method of the env"):
        UAMBRLSAC("CnnPolicy", "uambrl/Urban-v0", termination_fn="no_such_rule", ensemble_size=2)


@pytest.mark.parametrize("algo", ["uambrl_sac", "mab_sac", "mve_sac"])
def test_the_driving_yamls_name_the_footprint_rule(algo):
    assert yaml_hyperparams(algo, "uambrl/Urban-v0")["termination_fn"] == "footprint_crash"


def test_virtual_rollouts_of_the_driving_yaml_stay_finite_and_end_where_the_rule_says():
    kwargs, wrappers = algorithm_kwargs(
        "uambrl_sac",
        "uambrl/Urban-v0",
        0,
        {"learning_starts": 100, "batch_size": 16, "model_fit_kwargs": {"max_gradient_steps": 5}},
    )
    env = make_training_env("uambrl/Urban-v0", wrappers, None, None, 0)
    model = UAMBRLSAC(env=env, **kwargs)
    model.learn(150)
    starts = model.replay_buffer.sample(64).observations
    assert model.termination_fn == RULE and model._truncation.max_steps == 5
    rollouts = model_rollouts(model, starts)
    assert rollouts.lengths.sum() > 64
    assert th.isfinite(rollouts.next_observations["physical"]).all() and th.isfinite(rollouts.rewards).all()
    # one-step rollouts start at the stored observations: their ends are the rule's verdict on each row
    one_step = dataclasses.replace(model._truncation, horizon=1)
    rollouts = model_rollouts(model, starts, one_step)
    verdict = RULE(rollouts.observations, None, rollouts.next_observations)
    assert th.equal(rollouts.dones.bool(), verdict)


def test_the_offline_crash_rule_benchmark_writes_its_result_file(tmp_path):
    """``benchmarks/termination_detection.py --offline``'s smoke run: a random driver and a (tiny) trained
    agent, whose ensemble also gives the learned pose; every rule is scored one-step and open-loop."""
    kwargs, wrappers = algorithm_kwargs(
        "uambrl_sac",
        "uambrl/Urban-v0",
        0,
        {"learning_starts": 60, "batch_size": 8, "model_fit_kwargs": {"max_gradient_steps": 2}, "buffer_size": 300},
    )
    agent = UAMBRLSAC(env=make_training_env("uambrl/Urban-v0", wrappers, None, None, 0), **kwargs)
    agent.learn(80)
    agent.save(tmp_path / "uambrl_agent.zip")
    termination_detection_main(
        [
            *"--offline --random-steps 300 --agent-steps 60 --agents".split(),
            str(tmp_path / "uambrl_agent.zip"),
            "--model",
            str(tmp_path / "uambrl_agent.zip"),
            *"--max-runs 50 --out".split(),
            str(tmp_path),
        ]
    )
    result = json.loads((tmp_path / "termination_offline_s1.json").read_text())
    assert result["job"]["measurement"] == "termination_offline" and result["job"]["settings"]["max_runs"] == 50
    measured = result["measurements"]
    assert set(measured["drivers"]) == {"random", "uambrl_agent"}
    for scores in measured["drivers"].values():
        for rule in ("semantic_crash_next_frame", "semantic_crash_moved_frame", "footprint_crash"):
            assert set(scores["one_step"][rule]) == {"all", "off_road", "vehicle", "pedestrian"}
        gaps = scores["one_step"]["gaps_m"]["crash_free_steps_within"]
        assert list(gaps) == ["0.1", "0.2", "0.4"] and all(0.0 <= share <= 1.0 for share in gaps.values())
        loop = scores["open_loop"]
        assert {"real_footprint_crash", "learned_footprint_crash", "learned_semantic_crash_moved_frame"} <= set(loop)
        assert "false_end_gaps_m" in loop["real_footprint_crash"] and "false_end_gaps_m" not in loop["learned_footprint_crash"]
        for rule in ("exact_boxes", "exact_boxes_look_ahead"):
            assert set(scores["one_step"][rule]) == {"all", "off_road", "vehicle", "pedestrian"} and f"real_{rule}" in loop
            assert f"learned_{rule}" not in loop
        assert (
            0 <= loop["learned_footprint_crash"]["false_rate_per_step"] <= loop["learned_footprint_crash"]["rate_per_step"] <= 1
        )


def test_a_margin_grows_the_box_against_road_users_not_against_the_road_edges():
    beside = frame_with([(slice(48, 60), slice(35, 38))])  # 0.5 px (0.2 m) right of the box
    grown = dataclasses.replace(RULE, margin=0.25)
    start = state(beside)
    assert not RULE(start, None, state(beside), start=start, steps=1)[0]
    assert grown(start, None, state(beside), start=start, steps=1)[0]
    road = frame_with([])
    assert not grown(state(road), None, state(road, lateral=2.9))[0]  # the edges keep the env's exact box


# ----------------------------------------------------------------- the road users' exact boxes (config["road_users"])
BOX_RULE = gym.make("uambrl/Urban-v0", config={"road_users": 2}).unwrapped.footprint_crash()


def users(*rows: tuple[float, ...]) -> th.Tensor:
    """A (1, 2, 9) ``road_users`` value: rows of (pedestrian, forward, lateral, yaw, length, width, v_forward,
    v_lateral), present; missing rows are padding."""
    table = th.zeros(1, 2, 9)
    for index, row in enumerate(rows):
        table[0, index] = th.tensor([1.0, *row])
    return table


def box_crash(table: th.Tensor, yaw: float = 0.0, lateral: float = 0.0, steps: int = 1) -> dict[str, bool]:
    start = {"image": frame_with([]), "physical": th.tensor([[0.0, 0.0, 0.0]]), "road_users": table}
    following = {**start, "physical": th.tensor([[yaw, lateral, 0.0]])}
    return {kind: bool(flag[0]) for kind, flag in BOX_RULE.contacts(start, following, steps).items()}


def test_the_env_names_its_boxes_for_the_rule_and_the_model():
    assert BOX_RULE == dataclasses.replace(RULE, road_users_key="road_users")
    assert BOX_RULE.carried_keys == ("road_users",) and RULE.carried_keys == ()


def test_a_parked_car_a_few_centimetres_clear_is_no_crash_and_an_overlap_is():
    # the ego (5 m x 2 m) moves 0.4 m forward in one step; a 5 m x 2 m car beside it, 2.05 m centre to centre
    assert not box_crash(users((0.0, 0.4, -2.05, 0.0, 5.0, 2.0, 0.0, 0.0)))["vehicle"]
    assert box_crash(users((0.0, 0.4, -1.95, 0.0, 5.0, 2.0, 0.0, 0.0)))["vehicle"]
    ahead = (0.0, 5.45, 0.0, 0.0, 5.0, 2.0, 0.0, 0.0)  # rear edge 2.95 m ahead of the centre; front after a step 2.9
    assert not box_crash(users(ahead))["vehicle"] and box_crash(users(ahead), steps=2)["vehicle"]


def test_a_lane_change_heading_swings_the_front_corner_into_a_boxed_car():
    front_left = (0.0, 4.4, 2.0, 0.0, 5.0, 2.0, 0.0, 0.0)  # rear-right corner at (1.9, 1.0): 0 m beside the box's edge
    clear = users((0.0, 4.4, 2.1, 0.0, 5.0, 2.0, 0.0, 0.0))
    assert not box_crash(clear)["vehicle"]
    assert box_crash(clear, yaw=0.3)["vehicle"]  # turned left the front-left corner reaches lateral 1.69 m
    assert not box_crash(clear, yaw=-0.3)["vehicle"]
    assert box_crash(users(front_left))["vehicle"]  # touching counts, as the simulator's overlap test


def test_a_walking_pedestrian_is_where_its_velocity_takes_it():
    # 1 m x 1 m, 2 m ahead and 1.8 m to the left of the ego's centre (0.3 m clear of its left edge), walking right at
    # 1.5 m/s: 0.075 m per step, so after 5 steps (the ego 2 m ahead, level with it) it is 0.075 m into the ego's box
    walking = users((1.0, 2.0, 1.8, 0.0, 1.0, 1.0, 0.0, -1.5))
    assert not box_crash(walking, steps=1)["pedestrian"]
    assert box_crash(walking, steps=5)["pedestrian"] and not box_crash(walking, steps=5)["vehicle"]
    assert not box_crash(users((1.0, 2.0, 1.8, 0.0, 1.0, 1.0, 0.0, 0.0)), steps=5)["pedestrian"]  # standing: clear


def test_padding_rows_are_not_road_users():
    assert not any(box_crash(th.zeros(1, 2, 9)).values())


def test_the_box_rule_agrees_with_highway_envs_polygons_at_random_poses_near_each_road_user():
    from highway_env.utils import are_polygons_intersecting

    env = gym.make("uambrl/Urban-v0", config={"road_users": 4})
    env.reset(seed=0)
    u = env.unwrapped
    rule, g, ego = u.footprint_crash(), u.geometry, u.vehicle
    others = [o for o in (*u.road.vehicles, *u.road.objects) if o is not ego]
    rng = np.random.default_rng(0)
    agree = {"vehicle": [0, 0], "pedestrian": [0, 0]}  # [agreements, contacts]
    for _ in range(400):
        near = others[rng.integers(len(others))]
        ego.position = near.position + rng.uniform(-5.0, 5.0, 2) * np.array([1.0, 0.6])
        ego.heading = float(rng.uniform(-0.5, 0.5))
        users = th.as_tensor(u.road_user_boxes())[None]
        pose = th.tensor([[-ego.heading, g.lateral(ego.position[1]), 0.0]])
        obs = {"image": frame_with([]), "physical": pose, "road_users": users}
        flags = rule.contacts(obs, obs, 0)  # no step: the ego where it stands
        for kind in agree:
            truth = any(
                are_polygons_intersecting(ego.polygon(), o.polygon(), np.zeros(2), np.zeros(2))[0]
                for o in others
                if (type(o).__name__ == "Pedestrian") == (kind == "pedestrian")
            )
            agree[kind][0] += bool(flags[kind][0]) == truth
            agree[kind][1] += truth
    assert agree["vehicle"][1] >= 50 and agree["pedestrian"][1] >= 20  # real contacts among the poses
    assert agree["vehicle"][0] == agree["pedestrian"][0] == 400


def test_the_boxes_velocities_are_where_the_road_users_go():
    env = gym.make("uambrl/Urban-v0", config={"road_users": 4, "pedestrians": [{"x": 30.0}, {"x": 35.0}]})
    obs, _ = env.reset(seed=1)
    errors = []
    for _ in range(40):
        ego_before = env.unwrapped.vehicle.position.copy()
        following, *_ = env.step(np.zeros(1, np.float32))
        moved = following["road_users"][:, 2:4] - obs["road_users"][:, 2:4]
        ego_moved = env.unwrapped.vehicle.position - ego_before
        ego_moved = np.array([ego_moved[0], -ego_moved[1]])  # the road frame: lateral to the left
        walking = obs["road_users"][:, 1] > 0.5
        predicted = 0.05 * obs["road_users"][walking, 7:9]
        errors.extend(np.abs(moved[walking] + ego_moved - predicted).max(axis=1))  # rows sorted by distance may swap
        obs = following
    assert np.median(errors) < 1e-4  # a pedestrian redraws its heading now and then; between redraws it is exact


def test_the_ensemble_carries_the_boxes_from_the_rollouts_start_and_never_predicts_them(tmp_path):
    model = footprint_agent(
        gym.make("uambrl/Urban-v0", config={"road_users": 4}),
        buffer_size=200,
        learning_starts=40,
        batch_size=8,
        rollout_horizon=3,
        model_fit_kwargs={"max_gradient_steps": 2},
        seed=0,
    )
    model.learn(60)
    assert model.ensemble.carried_keys == ["road_users"] and model.ensemble.physical_dim == 3  # the physical state alone
    starts = model.replay_buffer.sample(16).observations
    rollouts = model_rollouts(model, starts)
    carried = rollouts.next_observations["road_users"]
    assert th.equal(carried, rollouts.observations["road_users"])  # every virtual state holds its start's boxes
    assert any(th.equal(row, start) for row in carried for start in starts["road_users"])
    model.save(tmp_path / "agent.zip")
    loaded = UAMBRLSAC.load(tmp_path / "agent.zip", device="cpu")
    assert loaded.ensemble.carried_keys == ["road_users"] and loaded.termination_fn == model.termination_fn
    with pytest.raises(ValueError, match=r"load\(\) builds with \['termination_fn'\].*carried_keys"):
        UAMBRLSAC.load(tmp_path / "agent.zip", device="cpu", termination_fn=None)  # the boxes would be predicted


def test_the_error_model_leaves_the_carried_boxes_out():
    model = footprint_agent(gym.make("uambrl/Urban-v0", config={"road_users": 4}), uncertainty="error_model", buffer_size=50)
    assert model.error_model.keys == ["image", "physical"]  # a virtual state's boxes are its rollout start's
