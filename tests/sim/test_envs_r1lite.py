"""R1-Lite-style env: OOD protocol, action modes, low-level API, cameras, errors."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_fbwm.sim.envs.ood import JointPerturbation
from lerobot_fbwm.sim.envs.r1lite import CUBE_HALF, JOINT_LOWER, JOINT_UPPER, MAX_DELTA_RAD, R1LiteEnv


@pytest.mark.parametrize("task", ["pick_place", "two_stage"])
def test_same_seed_same_scene_with_and_without_noise(task: str) -> None:
    clean, noisy = R1LiteEnv(task=task), R1LiteEnv(task=task, joint_noise_std=0.1)
    for seed in range(5):
        obs_clean, info_clean = clean.reset(seed=seed)
        obs_noisy, info_noisy = noisy.reset(seed=seed)
        # objects and pads identical, arm different
        np.testing.assert_array_equal(obs_clean["environment_state"], obs_noisy["environment_state"])
        np.testing.assert_array_equal(info_clean["joint_offset"], np.zeros(6))
        assert np.abs(info_noisy["joint_offset"]).max() > 1e-3
        np.testing.assert_allclose(
            noisy.joint_positions() - clean.joint_positions(), info_noisy["joint_offset"], atol=1e-6
        )
        assert info_noisy["joint_noise_std"] == 0.1
    # a seed reproduces its perturbation; another seed gives another one
    _, again = noisy.reset(seed=4)
    np.testing.assert_array_equal(again["joint_offset"], info_noisy["joint_offset"])
    _, other = noisy.reset(seed=5)
    assert not np.allclose(other["joint_offset"], info_noisy["joint_offset"])
    clean_scenes = {tuple(clean.reset(seed=s)[0]["environment_state"][:2]) for s in range(5)}
    assert len(clean_scenes) == 5  # the scene does depend on the seed


def test_offset_std_matches_sigma_and_is_unbiased() -> None:
    sigma, resets = 0.1, 400
    env = R1LiteEnv(joint_noise_std=sigma)
    offsets = np.stack([env.reset(seed=s)[1]["joint_offset"] for s in range(resets)])
    # the home pose is > 0.3 rad from every limit, so at sigma=0.1 clipping almost never happens
    n = offsets.size
    # sample std of n normals has relative standard error 1/sqrt(2n) = 1.4 %: +-6 % is > 4 SE
    assert abs(offsets.std() / sigma - 1.0) < 0.06
    assert abs(offsets.mean()) < 4 * sigma / np.sqrt(n)
    # each joint is perturbed independently
    per_joint = offsets.std(axis=0)
    assert np.all(np.abs(per_joint / sigma - 1.0) < 0.15)
    assert np.abs(np.corrcoef(offsets.T) - np.eye(6)).max() < 0.2


def test_perturbed_joints_stay_within_limits() -> None:
    env = R1LiteEnv(joint_noise_std=2.0)  # large enough that clipping is frequent
    at_limit = 0
    for seed in range(50):
        _, info = env.reset(seed=seed)
        q = env.joint_positions()
        assert np.all(q >= JOINT_LOWER - 1e-9) and np.all(q <= JOINT_UPPER + 1e-9)
        np.testing.assert_allclose(q - env.home_q, info["joint_offset"], atol=1e-6)
        at_limit += int(np.sum(np.isclose(q, JOINT_LOWER) | np.isclose(q, JOINT_UPPER)))
    assert at_limit > 20  # clipping really happened (and was reported after clipping)


def test_joint_perturbation_unit() -> None:
    with pytest.raises(ValueError, match="joint_noise_std"):
        JointPerturbation(-0.1)
    with pytest.raises(ValueError, match="joint_noise_std"):
        JointPerturbation(float("nan"))
    small, large = JointPerturbation(0.05), JointPerturbation(0.1)
    small.reseed(7)
    large.reseed(7)
    q = np.zeros(3)
    bound = np.full(3, np.inf)
    _, small_offset = small.perturb(q, -bound, bound)
    _, large_offset = large.perturb(q, -bound, bound)
    np.testing.assert_allclose(large_offset, 2 * small_offset)  # one direction per seed, scaled by sigma
    q_tilde, offset = large.perturb(q, np.full(3, -0.01), np.full(3, 0.01))
    assert np.all(np.abs(q_tilde) <= 0.01) and np.allclose(offset, q_tilde)


def test_delta_mode_keeps_the_perturbation_and_absolute_mode_erases_it() -> None:
    """A zero delta holds the perturbed pose, while replaying the in-distribution absolute home targets
    pulls the arm back within one step (so under absolute targets the shift reaches a policy through its
    observation only)."""
    delta = R1LiteEnv(action_mode="delta", joint_noise_std=0.1)
    absolute = R1LiteEnv(action_mode="absolute", joint_noise_std=0.1)
    _, info = delta.reset(seed=3)
    absolute.reset(seed=3)
    for _ in range(5):
        delta.step(np.append(np.zeros(6), 100.0))
        absolute.step(np.append(absolute.home_q, 100.0))
    assert np.abs(delta.joint_positions() - delta.home_q).max() > 0.5 * np.abs(info["joint_offset"]).max()
    assert np.abs(absolute.joint_positions() - absolute.home_q).max() < 0.02
    assert delta.action_space.high[0] == pytest.approx(MAX_DELTA_RAD)
    assert absolute.action_space.low[1] == pytest.approx(JOINT_LOWER[1])


def test_low_level_api() -> None:
    env = R1LiteEnv(render_mode=None, action_mode="delta")  # zero deltas hold the pose
    env.reset(seed=0)
    assert env.joint_positions().shape == (6,)
    assert env.gripper_position() == pytest.approx(100.0)
    target = env.home_q + np.array([0.2, 0.1, -0.1, 0.0, 0.1, 0.3])
    t0 = env.data.time
    for _ in range(15):
        env.apply_joint_targets(target, 0.0)
    assert env.data.time - t0 == pytest.approx(1.5)  # one control period (0.1 s) per call
    np.testing.assert_allclose(env.joint_positions(), target, atol=0.03)
    assert env.gripper_position() < 5.0
    env.apply_joint_targets(JOINT_UPPER + 1.0, 100.0)  # targets are clipped to the limits
    np.testing.assert_allclose(env.data.ctrl[:6], JOINT_UPPER)
    frames = env.render_cameras((48, 64))
    assert {k: v.shape for k, v in frames.items()} == {"head": (48, 64, 3), "wrist": (48, 64, 3)}
    assert env.render() is None  # render_mode=None
    env.close()


def test_cameras_see_the_objects() -> None:
    """The head view shows the red cube and the green pad (the prototype's camera hid them)."""
    env = R1LiteEnv(obs_type="pixels_agent_pos")
    red_px, green_px = [], []
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        head = obs["pixels"]["head"].astype(int)
        red_px.append(np.sum((head[..., 0] > 150) & (head[..., 1] < 80) & (head[..., 2] < 80)))
        green_px.append(np.sum((head[..., 1] > 120) & (head[..., 0] < 80) & (head[..., 2] < 100)))
    env.close()
    assert min(red_px) >= 20  # a 5 cm cube covers > 20 of the 96x96 pixels
    assert min(green_px) >= 30


def _place_cube(env: R1LiteEnv, index: int, xy: np.ndarray) -> None:
    adr = env._cube_qadr[index]
    env.data.qpos[adr : adr + 3] = [*xy, CUBE_HALF]
    env.data.qvel[:] = 0.0


def _hold_open(env: R1LiteEnv) -> dict:
    return env.step(np.append(np.zeros(6), 100.0))[4]


def test_two_stage_counts_only_in_order_and_released() -> None:
    env = R1LiteEnv(task="two_stage", action_mode="delta")
    env.reset(seed=0)
    _place_cube(env, 1, env.pad_position(1)[:2])  # blue cube on its pad first: out of order
    assert _hold_open(env) == {"is_success": False, "stage": 0}
    _place_cube(env, 0, env.pad_position(0)[:2])
    info = _hold_open(env)
    assert info["stage"] == 2 and not info["is_success"]  # both placed, but not in order
    env.reset(seed=0)
    _place_cube(env, 0, env.pad_position(0)[:2])
    assert _hold_open(env) == {"is_success": False, "stage": 1}
    _, reward, terminated, _, info = env.step(np.append(np.zeros(6), 100.0))
    assert not info["is_success"] and env.environment_state()[-1] == 1.0  # stage flag in the state
    _place_cube(env, 1, env.pad_position(1)[:2])
    _, reward, terminated, _, info = env.step(np.append(np.zeros(6), 100.0))
    assert info == {"is_success": True, "stage": 2} and terminated and reward == 1.0


def test_pick_place_needs_the_gripper_open() -> None:
    env = R1LiteEnv(action_mode="delta")
    env.reset(seed=1)
    _place_cube(env, 0, env.pad_position(0)[:2] + np.array([0.02, 0.0]))  # within the 3 cm tolerance
    _, reward, terminated, _, info = env.step(np.append(np.zeros(6), 0.0))  # closing the gripper
    for _ in range(3):
        _, reward, terminated, _, info = env.step(np.append(np.zeros(6), 0.0))
    assert not info["is_success"] and env.gripper_position() < 75
    _, reward, terminated, _, info = env.step(np.append(np.zeros(6), 100.0))
    _, reward, terminated, _, info = env.step(np.append(np.zeros(6), 100.0))
    assert info["is_success"] and terminated
    env.reset(seed=1)
    _place_cube(env, 0, env.pad_position(0)[:2] + np.array([0.04, 0.0]))  # outside the tolerance
    assert not _hold_open(env)["is_success"]


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown r1lite task 'stack'"):
        R1LiteEnv(task="stack")
    with pytest.raises(ValueError, match="joint_noise_std"):
        R1LiteEnv(joint_noise_std=-0.1)
    with pytest.raises(ValueError, match="at least 32x32"):
        R1LiteEnv(obs_type="pixels_agent_pos", image_height=16, image_width=16)
    with pytest.raises(ValueError, match="action_mode"):
        R1LiteEnv(action_mode="velocity")
    with pytest.raises(ValueError, match="obs_type"):
        R1LiteEnv(obs_type="pixels")


class _CentreFirstRng:
    """Puts the first point at the centre of the box, then draws like a normal generator."""

    def __init__(self, seed: int):
        self.rng, self.calls = np.random.default_rng(seed), 0

    def uniform(self, low: float, high: float) -> float:
        self.calls += 1
        return (low + high) / 2 if self.calls <= 2 else self.rng.uniform(low, high)


def test_object_sampling_redraws_when_the_first_pad_leaves_no_room() -> None:
    from lerobot_fbwm.sim.envs.r1lite import _sample_separated

    # Two-stage pads: from the centre of this box every point is < 0.11 away, so the second pad can
    # only be placed by drawing the first one again (this used to loop forever in an autoreset).
    rng = _CentreFirstRng(0)
    pads = _sample_separated(rng, 2, (0.20, 0.36), (0.08, 0.22), min_distance=0.11)
    assert len(pads) == 2 and np.linalg.norm(pads[0] - pads[1]) >= 0.11
    assert not np.allclose(pads[0], [0.28, 0.15])  # the centre was given up
    with pytest.raises(ValueError, match="Could not place 2 points 0.5 apart"):
        _sample_separated(np.random.default_rng(0), 2, (0.0, 0.1), (0.0, 0.1), min_distance=0.5)
