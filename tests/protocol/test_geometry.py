import dataclasses

import numpy as np
import pytest

from protocol.geometry import check_stroke, cylinder_kinematics, geometry_from_dict, load_geometry
from subjects.errors import IsotonicError


@pytest.fixture(scope="module")
def geometry():
    return load_geometry()


def test_stroke_covers_the_exercise_range(geometry, nominal_model):
    knee = np.arange(90.0, 44.5, -0.5)
    kin = cylinder_kinematics(geometry, nominal_model, knee)
    assert np.all(np.diff(kin.rod_position_m) > 0)  # the rod extends as the knee extends
    check_stroke(kin, 0.18, knee)
    assert kin.rod_position_m[0] > 0.01 and kin.rod_position_m[-1] < 0.17


def test_horizontal_at_start_and_moment_arms(geometry, nominal_model):
    kin = cylinder_kinematics(geometry, nominal_model, 90.0)
    np.testing.assert_allclose(kin.direction, [1.0, 0.0], atol=1e-12)
    # horizontal pull 0.20 m below the knee (and below the hip, which is level with the knee)
    assert kin.knee_moment_arm_m == pytest.approx(0.20)
    assert kin.hip_moment_arm_m == pytest.approx(-0.20)
    assert kin.length_m == pytest.approx(0.25)


def test_length_derivative_matches_finite_difference(geometry, nominal_model):
    knee = np.array([50.0, 70.0, 88.0])
    kin = cylinder_kinematics(geometry, nominal_model, knee)
    h = 1e-5
    fd = (cylinder_kinematics(geometry, nominal_model, knee + h).length_m - cylinder_kinematics(geometry, nominal_model, knee - h).length_m) / (2 * h)
    np.testing.assert_allclose(kin.dlength_dknee_m_per_deg, fd, rtol=1e-6)


def test_torque_column_is_virtual_work(geometry, nominal_model):
    """B's knee entry equals -dL/dtheta: the cylinder force times its length change is the work."""
    knee = np.array([45.0, 60.0, 90.0])
    kin = cylinder_kinematics(geometry, nominal_model, knee)
    dL_drad = kin.dlength_dknee_m_per_deg * 180 / np.pi
    # a push F on a lengthening cylinder does work F dL; the knee torque (flexion +) does tau d(flexion)
    np.testing.assert_allclose(kin.torque_per_N[:, 1], dL_drad, rtol=1e-9)


def test_stroke_violation_names_the_angle(geometry, nominal_model):
    tight = dataclasses.replace(geometry, retracted_length_m=0.26)
    knee = np.arange(90.0, 44.5, -0.5)
    with pytest.raises(IsotonicError, match="deg of knee flexion"):
        check_stroke(cylinder_kinematics(tight, nominal_model, knee), 0.18, knee)


def test_bad_geometry_names_the_field():
    doc = {"schema_version": 1, "posture": {"hip_flexion_deg": 90.0, "ankle_dorsiflexion_deg": 0.0},
           "cylinder_mount": {"pivot_from_knee_m": [-0.25, -0.2], "shank_attach_m": -0.2, "shank_attach_offset_m": 0.0, "retracted_length_m": 0.23},
           "support": {"seat_carries_leg_weight": True, "device_hip_support": 0.0}}
    with pytest.raises(IsotonicError, match=r"\[cylinder_mount\]: shank_attach_m must be a finite number of m above 0"):
        geometry_from_dict(doc)
    doc["cylinder_mount"]["shank_attach_m"] = 0.2
    doc["support"]["device_hip_support"] = 1.5
    with pytest.raises(IsotonicError, match="device_hip_support"):
        geometry_from_dict(doc)
    doc["support"]["device_hip_support"] = 0.0
    del doc["posture"]["hip_flexion_deg"]
    with pytest.raises(IsotonicError, match="hip_flexion_deg"):
        geometry_from_dict(doc)


def test_rod_position_of_a_posed_leg_is_the_kinematics_rod_position(geometry, nominal_model):
    """fit_device's search poses the leg once (rod_position_at_pose_m): the same numbers as
    cylinder_kinematics, for other mounts too."""
    from protocol.geometry import rod_position_at_pose_m
    from subjects.leg import leg_pose, shank_pose

    rng = np.random.default_rng(1)
    knee, hip, ankle = rng.uniform(0, 100, 3000), rng.uniform(80, 100, 3000), rng.uniform(-10, 10, 3000)
    for g in (geometry, dataclasses.replace(geometry, shank_attach_m=0.3, pivot_from_knee_m=(0.55, -0.31))):
        ref = cylinder_kinematics(g, nominal_model, knee, hip, ankle, seated_hip_flexion_deg=93.0).rod_position_m
        for pose in (shank_pose(nominal_model, hip, knee, ankle), leg_pose(nominal_model, hip, knee, ankle)):
            assert rod_position_at_pose_m(g, nominal_model, pose, seated_hip_flexion_deg=93.0).tobytes() == ref.tobytes()


def _previous_cylinder_kinematics(geometry, model, knee, hip, ankle, seated_hip_flexion_deg):
    """cylinder_kinematics as array expressions (before its compiled kernel): the reference."""
    from protocol.geometry import chair_pivot_m, rod_eye_m
    from subjects.leg import shank_force_torques, shank_pose

    pivot = chair_pivot_m(geometry, model, seated_hip_flexion_deg)
    pose = shank_pose(model, hip, np.asarray(knee, float), ankle)
    eye = rod_eye_m(geometry, pose)
    span = eye - pivot
    length = np.linalg.norm(span, axis=-1)
    direction = span / length[..., None]
    r = eye - pose.knee
    dlength = np.sum(np.stack([r[..., 1], -r[..., 0]], axis=-1) * direction, axis=-1) * (np.pi / 180.0)
    return dict(length_m=length, rod_position_m=length - geometry.retracted_length_m, direction=direction,
                torque_per_N=shank_force_torques(pose, eye, direction), dlength_dknee_m_per_deg=dlength)


@pytest.mark.parametrize("shape", ["scalar", "vector", "broadcast"])
def test_cylinder_kinematics_kernel_equals_the_array_expressions_bit_for_bit(geometry, nominal_model, shape):
    """The compiled kernels of cylinder_kinematics and rod_position_at_pose_m give the numbers of
    the array expressions they replace, an offset cuff and a given pose included."""
    from protocol.geometry import rod_position_at_pose_m
    from subjects.leg import shank_pose

    rng = np.random.default_rng(2)
    if shape == "scalar":
        knee, hip, ankle = 37.5, 92.0, -4.0
    elif shape == "vector":
        knee, hip, ankle = rng.uniform(-5, 120, 5000), rng.uniform(70, 110, 5000), rng.uniform(-10, 10, 5000)
    else:
        knee, hip, ankle = rng.uniform(0, 100, 30), rng.uniform(80, 100, (4, 1)), 3.0
    for g in (geometry, dataclasses.replace(geometry, shank_attach_offset_m=0.031, pivot_from_knee_m=(0.55, -0.31))):
        ref = _previous_cylinder_kinematics(g, nominal_model, knee, hip, ankle, 93.0)
        for pose in (None, shank_pose(nominal_model, hip, knee, ankle)):
            kin = cylinder_kinematics(g, nominal_model, knee, hip, ankle, seated_hip_flexion_deg=93.0, pose=pose)
            for name, value in ref.items():
                got = getattr(kin, name)
                assert np.shape(got) == np.shape(value) and np.asarray(got).tobytes() == np.asarray(value).tobytes(), name
        rod = rod_position_at_pose_m(g, nominal_model, shank_pose(nominal_model, hip, knee, ankle), seated_hip_flexion_deg=93.0)
        assert np.shape(rod) == np.shape(ref["rod_position_m"]) and np.asarray(rod).tobytes() == np.asarray(ref["rod_position_m"]).tobytes()
