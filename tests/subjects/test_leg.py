import numpy as np
import pytest

from subjects.leg import gravity_torques, leg_pose, shank_force_torques


def test_pose_seated(nominal_model):
    pose = leg_pose(nominal_model, 90.0, 90.0, 0.0)
    np.testing.assert_allclose(pose.knee, [0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(pose.ankle, [0.5, -0.45], atol=1e-12)
    np.testing.assert_allclose(pose.foot_dir, [1.0, 0.0], atol=1e-12)


def test_gravity_straight_leg_held_horizontal(nominal_model):
    """Hip 90, knee 0: shank and foot stick straight out; torques are weight x horizontal lever."""
    an = nominal_model.anthropometry
    g = an.gravity_m_per_s2
    tau = gravity_torques(nominal_model, 90.0, 0.0, 0.0)
    # foot COM 0.08 m beyond the ankle along the foot axis, which points down when the shank is horizontal
    shank_lever = an.shank_com_m
    foot_lever = an.shank_length_m
    knee = g * (an.shank_mass_kg * shank_lever + an.foot_mass_kg * foot_lever)
    hip = g * (an.thigh_mass_kg * an.thigh_com_m + an.shank_mass_kg * (0.5 + shank_lever) + an.foot_mass_kg * (0.5 + foot_lever))
    assert tau[1] == pytest.approx(knee)
    assert tau[0] == pytest.approx(hip)
    assert tau[2] == pytest.approx(0.0, abs=1e-12)
    assert knee > 0  # gravity flexes a straight knee


def test_gravity_hanging_leg_standing(nominal_model):
    tau = gravity_torques(nominal_model, 0.0, 0.0, 0.0)
    # standing, everything below the hip: only the foot's forward offset loads the joints
    an = nominal_model.anthropometry
    foot = an.foot_mass_kg * an.gravity_m_per_s2 * an.foot_com_m
    np.testing.assert_allclose(tau, [foot, foot, foot], atol=1e-12)


def test_gravity_vectorised(nominal_model):
    knee = np.linspace(0, 90, 7)
    batched = gravity_torques(nominal_model, 90.0, knee, 0.0)
    single = np.array([gravity_torques(nominal_model, 90.0, k, 0.0) for k in knee])
    np.testing.assert_allclose(batched, single)
    # knee gravity torque falls monotonically to the foot's share as the shank hangs vertical
    assert np.all(np.diff(batched[:, 1]) < 0)


def test_shank_force_signs(nominal_model):
    """A forward push on the hanging shank extends the knee (negative) and flexes the hip (negative)."""
    pose = leg_pose(nominal_model, 90.0, 90.0, 0.0)
    point = pose.knee + 0.3 * pose.shank_dir
    b = shank_force_torques(pose, point, np.array([1.0, 0.0]))
    assert b[1] == pytest.approx(-0.3)
    assert b[0] == pytest.approx(-0.3)
    assert b[2] == 0.0


def _previous_leg_pose(model, hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg):
    """leg_pose as it was (np.stack per unit vector): the reference for the faster one."""
    unit = lambda a: np.stack([np.sin(a), -np.cos(a)], axis=-1)  # noqa: E731
    h, k, a = np.broadcast_arrays(np.deg2rad(np.asarray(hip_flexion_deg, float)), np.deg2rad(np.asarray(knee_flexion_deg, float)),
                                  np.deg2rad(np.asarray(ankle_dorsiflexion_deg, float)))
    an = model.anthropometry
    shank_angle = h - k
    foot_angle = shank_angle + np.pi / 2 + a
    thigh_dir, shank_dir, foot_dir = unit(h), unit(shank_angle), unit(foot_angle)
    hip = np.zeros(h.shape + (2,))
    knee = hip + an.thigh_length_m * thigh_dir
    ankle = knee + an.shank_length_m * shank_dir
    foot_com_dir = unit(foot_angle - np.deg2rad(an.foot_com_angle_deg))
    return dict(hip=hip, knee=knee, ankle=ankle, thigh_dir=thigh_dir, shank_dir=shank_dir, foot_dir=foot_dir,
                thigh_com=hip + an.thigh_com_m * thigh_dir, shank_com=knee + an.shank_com_m * shank_dir,
                foot_com=ankle + an.foot_com_m * foot_com_dir)


@pytest.mark.parametrize("shape", ["scalar", "vector", "broadcast"])
def test_leg_pose_and_shank_pose_equal_the_previous_formula_bit_for_bit(nominal_model, shape):
    from subjects.leg import shank_pose

    rng = np.random.default_rng(0)
    if shape == "scalar":
        args = (92.0, 37.5, -4.0)
    elif shape == "vector":
        args = tuple(rng.uniform(lo, hi, 5000) for lo, hi in ((70, 110), (0, 120), (-20, 20)))
    else:
        args = (rng.uniform(70, 110, (40, 1)), rng.uniform(0, 120, 30), 3.0)
    ref = _previous_leg_pose(nominal_model, *args)
    pose = leg_pose(nominal_model, *args)
    for name, value in ref.items():
        assert getattr(pose, name).tobytes() == value.tobytes(), name
    shank = shank_pose(nominal_model, *args)
    for name in ("hip", "knee", "shank_dir", "thigh_dir"):
        assert getattr(shank, name).tobytes() == ref[name].tobytes(), name


@pytest.mark.parametrize("shape", ["scalar", "vector", "broadcast"])
def test_gravity_torques_equal_the_leg_pose_formula_bit_for_bit(nominal_model, shape):
    """gravity_torques takes only the sines and fuses the arithmetic: the numbers of the formula on
    the full leg_pose it replaced."""
    rng = np.random.default_rng(1)
    if shape == "scalar":
        args = (92.0, 37.5, -4.0)
    elif shape == "vector":
        args = tuple(rng.uniform(lo, hi, 5000) for lo, hi in ((-20, 120), (-10, 140), (-40, 40)))
    else:
        args = (rng.uniform(70, 110, (40, 1)), rng.uniform(0, 120, 30), 3.0)
    pose = leg_pose(nominal_model, *args)
    an = nominal_model.anthropometry
    g = an.gravity_m_per_s2
    w_thigh, w_shank, w_foot = an.thigh_mass_kg * g, an.shank_mass_kg * g, an.foot_mass_kg * g
    x = lambda p: p[..., 0]  # noqa: E731
    tau_ankle = w_foot * (x(pose.foot_com) - x(pose.ankle))
    tau_knee = w_shank * (x(pose.shank_com) - x(pose.knee)) + w_foot * (x(pose.foot_com) - x(pose.knee))
    tau_hip = (w_thigh * x(pose.thigh_com) + w_shank * x(pose.shank_com) + w_foot * x(pose.foot_com)
               - (w_thigh + w_shank + w_foot) * x(pose.hip))
    ref = np.stack([tau_hip, tau_knee, tau_ankle], axis=-1)
    out = gravity_torques(nominal_model, *args)
    assert out.shape == ref.shape and out.tobytes() == ref.tobytes()
    # The sines taken from a pose of the same postures (the device's kinematics) give the same numbers.
    from subjects.leg import shank_pose

    for pose in (shank_pose(nominal_model, *args), pose):
        assert gravity_torques(nominal_model, *args, pose=pose).tobytes() == ref.tobytes()
