"""The LEAP hand model: joint table, forward kinematics, collision primitives and conversions."""
import numpy as np
import pytest
import torch

from dcubed_ros.hand import (JOINT_NAMES, LINK_INDEX, LOWER, MOTOR_IDS, PRIMITIVES, UPPER, clamp_to_limits,
                             fingertip_positions, forward_kinematics, joint_names, joint_positions,
                             limit_violations, primitive_poses)
from dcubed_ros.hand import conversions as cv
from dcubed_ros.hand.kinematics import JOINT_ORIGINS

RNG = np.random.default_rng(0)


def random_q(n):
    return RNG.uniform(LOWER, UPPER, size=(n, 16))


# --- joint table -------------------------------------------------------------------------------------

def test_joint_table_is_in_motor_id_order_with_unique_names():
    assert MOTOR_IDS == tuple(range(16))
    assert len(set(JOINT_NAMES)) == 16
    assert np.all(LOWER < 0) and np.all(UPPER > 0)  # the open hand (0) is inside every range
    assert JOINT_NAMES[0] == "index_mcp_side" and JOINT_NAMES[15] == "thumb_ipl"


def test_left_hand_names_carry_prefix():
    left = joint_names("left")
    assert left == ["left_" + n for n in JOINT_NAMES]
    with pytest.raises(ValueError, match="side"):
        joint_names("middle")


def test_limit_violations_name_the_joint():
    q = np.zeros(16)
    q[13] = 3.0
    q[2] = np.nan
    bad = limit_violations(q)
    assert len(bad) == 2
    assert any("thumb_axl" in b and "motor 13" in b for b in bad)
    assert any("index_pip" in b for b in bad)
    assert limit_violations(np.zeros(16)) == []
    np.testing.assert_allclose(clamp_to_limits(np.full(16, 10.0)), UPPER)


def test_wrong_joint_count_is_refused():
    with pytest.raises(ValueError, match="16"):
        forward_kinematics(np.zeros(15))
    with pytest.raises(ValueError, match="16"):
        cv.sim_to_ticks(np.zeros((3, 17)))


# --- forward kinematics ------------------------------------------------------------------------------

def test_zero_pose_matches_hand_computed_index_pip():
    # Joint 1 (palm -> mcp_joint): origin p1 = (-0.007095, 0.023058, -0.018722), rpy (pi/2, pi/2, 0)
    # R1 = Ry(pi/2) Rx(pi/2) = [[0,1,0],[0,0,-1],[-1,0,0]]. At q = 0 the pip frame sits at
    # p1 + R1 (-0.0122, 0.0381, 0.0145) = p1 + (0.0381, -0.0145, 0.0122).
    expected = np.array([-0.007095 + 0.0381, 0.023058 - 0.0145, -0.018722 + 0.0122])
    p = joint_positions(np.zeros(16))
    np.testing.assert_allclose(p[LINK_INDEX["pip"]], expected, atol=1e-6)
    # Joint 12 (palm -> pip_4) has only a translation plus Ry(pi/2): its origin is the table's xyz.
    np.testing.assert_allclose(p[LINK_INDEX["pip_4"]], [-0.069395, -0.001242, -0.021622], atol=1e-9)


def test_open_hand_fingers_are_straight_parallel_and_evenly_spaced():
    tips = fingertip_positions(np.zeros(16))
    # index, middle, ring point along palm +x at the same reach and height
    np.testing.assert_allclose(tips[:3, 0], tips[0, 0], atol=1e-6)
    np.testing.assert_allclose(tips[:3, 2], tips[0, 2], atol=1e-6)
    spacing = -np.diff(tips[:3, 1])
    np.testing.assert_allclose(spacing, 0.04545, atol=1e-4)  # MCP spacing from the URDF
    assert tips[0, 0] > 0.1  # fingers reach past the palm


def test_link_lengths_do_not_depend_on_joint_angles():
    q = random_q(64)
    p = joint_positions(q)
    for motor_id, (parent, child, xyz, _) in JOINT_ORIGINS.items():
        d = np.linalg.norm(p[:, LINK_INDEX[child]] - p[:, LINK_INDEX[parent]], axis=-1)
        np.testing.assert_allclose(d, np.linalg.norm(xyz), atol=1e-9, err_msg=f"joint {motor_id}")


def test_mcp_flexed_90_degrees_points_the_finger_out_of_the_palm():
    # MCP forward rotates about palm +y through the MCP centre. The open index tip sits at
    # mcp + (0.1252, -0.0004, -0.0008); a quarter turn maps (x, z) -> (z, -x): mcp + (-0.0008, -0.0004, -0.1252).
    q = np.zeros(16)
    q[1] = np.pi / 2
    mcp = joint_positions(q)[LINK_INDEX["mcp_joint"]]
    np.testing.assert_allclose(fingertip_positions(q)[0] - mcp, [-0.0008, -0.0004, -0.1252], atol=2e-4)
    # the other fingers did not move
    np.testing.assert_allclose(fingertip_positions(q)[1:], fingertip_positions(np.zeros(16))[1:], atol=1e-12)


def test_fully_flexed_fingers_curl_up():
    q = np.zeros(16)
    for mcp, pip, dip in ((1, 2, 3), (5, 6, 7), (9, 10, 11)):
        q[[mcp, pip, dip]] = UPPER[[mcp, pip, dip]]
    open_tips, flexed_tips = fingertip_positions(np.zeros(16)), fingertip_positions(q)
    mcp = joint_positions(q)[[LINK_INDEX["mcp_joint"], LINK_INDEX["mcp_joint_2"], LINK_INDEX["mcp_joint_3"]]]
    for f in range(3):
        # the chain length is unchanged, but the straight-line span of a curled finger is a fraction of it
        assert np.linalg.norm(flexed_tips[f] - mcp[f]) < 0.5 * np.linalg.norm(open_tips[f] - mcp[f])
        assert flexed_tips[f, 0] < open_tips[f, 0] - 0.08, "a curled finger reaches less far"


def test_rotations_stay_orthonormal_and_batched_shapes():
    q = random_q(10).reshape(2, 5, 16)
    t = forward_kinematics(q)
    assert t.shape == (2, 5, 17, 4, 4)
    r = t[..., :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)


def test_torch_matches_numpy_and_is_differentiable():
    q = random_q(4)
    qt = torch.tensor(q, requires_grad=True)
    tt = forward_kinematics(qt)
    np.testing.assert_allclose(tt.detach().numpy(), forward_kinematics(q), atol=1e-12)
    fingertip_positions(qt)[..., 2].sum().backward()
    assert torch.all(torch.isfinite(qt.grad)) and qt.grad.abs().sum() > 0


def test_left_hand_is_a_mirror():
    q = random_q(3)
    right, left = fingertip_positions(q), fingertip_positions(q, "left")
    np.testing.assert_allclose(left, right * np.array([1, -1, 1]), atol=1e-12)
    lp = primitive_poses(q, "left")
    np.testing.assert_allclose(np.linalg.det(lp[..., :3, :3]), 1.0, atol=1e-9)


def test_capsules_cover_the_chain_from_palm_to_tip():
    poses = primitive_poses(np.zeros(16))
    assert poses.shape == (len(PRIMITIVES), 4, 4)
    # every finger capsule's end points are joint centres or a tip: check the distal index capsule
    i = [p.name for p in PRIMITIVES].index("index:fingertip")
    half = PRIMITIVES[i].size[1]
    end = poses[i, :3, 3] + half * poses[i, :3, 1]
    np.testing.assert_allclose(end, fingertip_positions(np.zeros(16))[0], atol=1e-9)


# --- conversions -------------------------------------------------------------------------------------

def test_open_hand_is_the_middle_of_the_encoder_turn():
    np.testing.assert_array_equal(cv.sim_to_ticks(np.zeros(16)), np.full(16, 2048))


def test_ticks_round_not_truncate():
    q = np.zeros(16)
    q[0] = -1e-6  # pi - eps in motor radians: truncation would give 2047
    assert cv.sim_to_ticks(q)[0] == 2048
    q[0] = 0.6 * cv.RAD_PER_TICK
    assert cv.sim_to_ticks(q)[0] == 2049


def test_round_trips():
    q = random_q(100)
    back = cv.ticks_to_sim(cv.sim_to_ticks(q))
    assert np.max(np.abs(back - q)) <= 0.5 * cv.RAD_PER_TICK + 1e-12
    lo, hi = cv.limit_ticks()
    ticks = RNG.integers(lo, hi + 1, size=(100, 16))
    np.testing.assert_array_equal(cv.sim_to_ticks(cv.ticks_to_sim(ticks)), ticks)
    np.testing.assert_allclose(cv.motor_to_sim(cv.sim_to_motor(q)), q)
    np.testing.assert_allclose(cv.from_unit_range(cv.to_unit_range(q)), q, atol=1e-12)
    w = np.linspace(-5, 5, 11)
    np.testing.assert_allclose(cv.velocity_units_to_rad_s(cv.rad_s_to_velocity_units(w)), w,
                               atol=0.5 * cv.RAD_PER_S_PER_VELOCITY_UNIT)
    for v in (-2**31, -1, 0, 1, 2**31 - 1):
        assert cv.to_signed(cv.to_unsigned(v, 32), 32) == v
    assert cv.to_unsigned(-1, 32) == 0xFFFFFFFF
    assert cv.to_signed(0xFFFF, 16) == -1


def test_limit_ticks_match_reference_table():
    lo, hi = cv.limit_ticks()
    # reference/leap.md: MCP side 1365..2731, MCP forward 1843..3502, thumb 15 1174..3274 (+-1 tick)
    assert abs(lo[0] - 1365) <= 1 and abs(hi[0] - 2731) <= 1
    assert abs(lo[1] - 1843) <= 1 and abs(hi[1] - 3502) <= 1
    assert abs(lo[15] - 1174) <= 1 and abs(hi[15] - 3274) <= 1


def test_clamp_on_the_way_to_the_motor_and_nan_refused():
    q = np.full(16, 10.0)
    np.testing.assert_array_equal(cv.sim_to_ticks(q), cv.motor_to_ticks(cv.sim_to_motor(UPPER)))
    assert np.all(cv.sim_to_ticks(-q) >= cv.limit_ticks()[0] - 1)
    q[4] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        cv.sim_to_ticks(q)
    with pytest.raises(ValueError, match="fit"):
        cv.to_unsigned(2**31, 32)
