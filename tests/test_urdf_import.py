"""URDF import: round trips of the shipped robots, and a hand-written URDF biped checked
against Pinocchio loaded from that URDF itself (not from our export)."""

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from hybridstab import models
from hybridstab.models.description import DescriptionError
from hybridstab.models.importer import import_urdf
from hybridstab.models.robot import Robot

BIPED = Path(__file__).parent / "data" / "biped3d.urdf"
LEG_JOINTS = ("hip_roll", "hip_pitch", "knee")
COORDINATES = (
    "torso_yaw",
    "torso_roll",
    "torso_pitch",
    *(f"stance_{j}" for j in LEG_JOINTS),
    *(f"swing_{j}" for j in LEG_JOINTS),
)


def random_states(n, count, seed=0):
    rng = np.random.default_rng(seed)
    return [np.concatenate((rng.uniform(-0.4, 0.4, n), rng.normal(size=n))) for _ in range(count)]


def assert_close(actual, expected, rtol):
    expected = np.asarray(expected, float)
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rtol * scale)


def foot(link, point=(0.0, 0.0, 0.0)):
    return f"{link}:" + ",".join(repr(float(v)) for v in point)


def edit(text, anchor, old, new):
    """``text`` with the first ``old`` after ``anchor`` replaced by ``new``."""
    at = text.index(anchor)
    where = text.index(old, at)
    return text[:where] + new + text[where + len(old) :]


# -- round trip of the shipped robots ---------------------------------------------------------


@pytest.mark.parametrize("feet", ["link:point", "frame"])
@pytest.mark.parametrize("name", models.ROBOTS)
def test_shipped_robots_round_trip(name, feet, tmp_path):
    """Export, import with the shipped feet (as link and point, or as the export's contact
    frames): the same robot."""
    shipped = models.load(name)
    path = tmp_path / f"{name}.urdf"
    path.write_text(shipped.to_urdf())
    st, sw = (shipped.desc.contact(c) for c in ("stance_foot", "swing_foot"))
    if feet == "frame":
        stance, swing = "stance_foot_point", "swing_foot_point"
    else:
        stance, swing = foot(st.link, st.point), foot(sw.link, sw.point)
    imported = import_urdf(path, stance_foot=stance, swing_foot=swing)
    desc = imported.description
    assert desc.base == shipped.desc.base and desc.base_link == shipped.desc.base_link
    assert desc.coordinates == shipped.coordinates
    assert desc.relabel == shipped.desc.relabel
    assert desc.sensors == shipped.desc.sensors
    assert imported.renamed == {j.name: j.name for j in shipped.desc.joints}
    assert imported.frozen == ()
    assert desc.total_mass == pytest.approx(shipped.desc.total_mass, rel=1e-14)
    assert [c.link for c in desc.contacts] == [st.link, sw.link]
    for a, b in zip(desc.joints, shipped.desc.joints, strict=True):
        assert (a.lower, a.upper, a.effort) == (b.lower, b.upper, b.effort)
    robot = Robot(desc)
    for x in random_states(robot.nq, 3, seed=1):
        q, dq = np.split(x, 2)
        assert_close(robot.mass_matrix(q), shipped.mass_matrix(q), 1e-10)
        assert_close(robot.bias(q, dq), shipped.bias(q, dq), 1e-10)
        assert_close(robot.impact(x), shipped.impact(x), 1e-10)
        assert_close(robot.impact_impulse(x), shipped.impact_impulse(x), 1e-10)
        assert_close(robot.output(x), shipped.output(x), 1e-10)


# -- the hand-written biped against Pinocchio -------------------------------------------------


def variant(tmp_path, name):
    """biped3d.urdf, or a copy with two axes turned the other way (and their limits with
    them): the same robot, whose URDF angles of those joints have the other sign."""
    if name == "biped3d":
        return BIPED
    assert name == "flipped"  # right knee and left hip roll axes reversed
    text = BIPED.read_text()
    text = edit(text, '<joint name="RKnee"', '<axis xyz="0 1 0"/>', '<axis xyz="0 -1 0"/>')
    text = edit(text, '<joint name="RKnee"', 'lower="0" upper="2.3"', 'lower="-2.3" upper="0"')
    text = edit(text, '<joint name="LHipRoll"', '<axis xyz="0 -1 0"/>', '<axis xyz="0 1 0"/>')
    text = edit(text, '<joint name="LHipRoll"', 'lower="-0.35" upper="0.5"',
                'lower="-0.5" upper="0.35"')  # fmt: skip
    path = tmp_path / "flipped.urdf"
    path.write_text(text)
    return path


def base_root_joint():
    """Our base coordinates x, y, z, yaw, roll, pitch as one Pinocchio joint: the
    composite's placement is the product in order, so R = Rz(yaw) Rx(roll) Ry(pitch)."""
    root = pin.JointModelComposite()
    for joint in (
        pin.JointModelPX(),
        pin.JointModelPY(),
        pin.JointModelPZ(),
        pin.JointModelRZ(),
        pin.JointModelRX(),
        pin.JointModelRY(),
    ):
        root.addJoint(joint)
    return root


def pinocchio_biped(path, frozen):
    full = pin.buildModelFromUrdf(str(path), base_root_joint())
    model = pin.buildReducedModel(
        full, [full.getJointId(name) for name in frozen], pin.neutral(full)
    )  # the importer freezes the arm joints at zero
    model.gravity.linear[:] = [0.0, 0.0, -9.81]
    return full, model


def add_foot(model, frame, offset):
    """An operational frame at ``offset`` in URDF frame ``frame``."""
    parent = model.frames[model.getFrameId(frame)]
    placement = parent.placement * pin.SE3(np.eye(3), np.asarray(offset, float))
    return model.addFrame(
        pin.Frame(f"{frame}_foot", parent.parentJoint, placement, pin.FrameType.OP_FRAME)
    )


def permutation(robot, imported, model):
    """E with v_pin = E q̇_e: our extended coordinates in Pinocchio's velocity order, with
    the importer's sign per joint (q = sign · q_URDF)."""
    assert model.nv == robot.tree.ne
    E = np.zeros((model.nv, robot.tree.ne))
    E[:6, :6] = np.eye(6)  # the root composite realizes our base chain, in its order
    for k, name in enumerate(robot.tree.names[6:], start=6):
        joint = model.joints[model.getJointId(imported.renamed[name])]
        assert joint.nq == joint.nv == 1
        E[joint.idx_v, k] = imported.signs[name]
    return E


def pin_reduced(robot, model, E, st_id, sw_id, x):
    """D, H, q̇_e⁺ and Λ of the pinned-stance model computed with Pinocchio, in our order."""
    data = model.createData()
    qe, dqe = robot.extended_state(x)
    q_pin, v_pin = E @ qe, E @ dqe
    frame = pin.LOCAL_WORLD_ALIGNED
    pin.computeJointJacobians(model, data, q_pin)
    pin.framesForwardKinematics(model, data, q_pin)
    assert np.abs(data.oMf[st_id].translation).max() < 1e-12  # the stance foot is pinned
    J_st = pin.getFrameJacobian(model, data, st_id, frame)[:3] @ E
    J_sw = pin.getFrameJacobian(model, data, sw_id, frame)[:3] @ E
    T = np.vstack((-J_st[:, 3:], np.eye(robot.nq)))
    pin.forwardKinematics(model, data, q_pin, v_pin, np.zeros(model.nv))
    drift = pin.getFrameClassicalAcceleration(model, data, st_id, frame).linear
    c = np.concatenate((-drift, np.zeros(robot.nq)))
    M = pin.crba(model, data, q_pin)
    M = E.T @ (np.triu(M) + np.triu(M, 1).T) @ E
    h = E.T @ pin.rnea(model, data, q_pin, v_pin, np.zeros(model.nv))
    D = T.T @ M @ T
    H = T.T @ (M @ c + h)
    kkt = np.block([[M, -J_sw.T], [J_sw, np.zeros((3, 3))]])
    sol = np.linalg.solve(kkt, np.concatenate((M @ dqe, np.zeros(3))))
    return D, H, sol[: robot.tree.ne], sol[robot.tree.ne :], data


def euler_zxy(R):
    """(yaw, roll, pitch) with R = Rz(yaw) Rx(roll) Ry(pitch), as the IMU outputs."""
    return np.array(
        [np.arctan2(-R[0, 1], R[1, 1]), np.arcsin(R[2, 1]), np.arctan2(-R[2, 0], R[2, 2])]
    )


CASES = [  # (URDF variant, stance foot, swing foot)
    ("biped3d", ("r_sole", (0.03, 0.0, -0.01)), ("l_sole", (0.03, 0.0, -0.01))),
    ("biped3d", ("l_sole", (0.0, 0.0, 0.0)), ("r_sole", (0.0, 0.0, 0.0))),
    ("flipped", ("r_sole", (0.0, 0.0, 0.0)), ("l_sole", (0.0, 0.0, 0.0))),
]


@pytest.mark.parametrize(("urdf", "stance", "swing"), CASES)
def test_biped_matches_pinocchio_from_the_urdf(urdf, stance, swing, tmp_path):
    path = variant(tmp_path, urdf)
    imported = import_urdf(path, stance_foot=foot(*stance), swing_foot=foot(*swing))
    robot = Robot(imported.description)
    assert robot.coordinates == COORDINATES
    _, model = pinocchio_biped(path, imported.frozen)
    st_id, sw_id = add_foot(model, *stance), add_foot(model, *swing)
    E = permutation(robot, imported, model)
    P = robot._relabel_matrix
    R0 = {}  # URDF link orientations at q = 0 in the base frame (the model's link frames)
    data0 = model.createData()
    pin.framesForwardKinematics(model, data0, pin.neutral(model))
    for link in robot.desc.sensor_links("imu15"):
        R0[link] = data0.oMf[model.getFrameId(link)].rotation
    for x in random_states(robot.nq, 4, seed=2):
        q, dq = np.split(x, 2)
        D, H, dqe_plus, impulse, data = pin_reduced(robot, model, E, st_id, sw_id, x)
        assert_close(robot.mass_matrix(q), D, 1e-9)
        assert_close(robot.bias(q, dq), H, 1e-9)
        x_plus = robot.impact(x)
        np.testing.assert_allclose(x_plus[: robot.nq], P @ q, atol=1e-15)
        assert_close(x_plus[robot.nq :], P @ dqe_plus[3:], 1e-9)
        assert_close(robot.impact_impulse(x), impulse, 1e-9)
        # IMUs read the world orientation of frames parallel to the base's at q = 0.
        expected = [
            euler_zxy(data.oMf[model.getFrameId(link)].rotation @ R0[link].T)
            for link in robot.desc.sensor_links("imu15")
        ]
        assert_close(robot.output(x), np.concatenate(expected), 1e-9)


@pytest.mark.parametrize("urdf", ["biped3d", "flipped"])
def test_relabelling_is_the_mirror_of_pinocchio_dynamics(urdf, tmp_path):
    """The relabel table the importer derives is a symmetry of the URDF robot: mirroring
    the free-floating state (y → −y, legs swapped with the table's signs) mirrors the
    accelerations Pinocchio computes."""
    path = variant(tmp_path, urdf)
    imported = import_urdf(path, stance_foot="r_sole", swing_foot="l_sole")
    robot = Robot(imported.description)
    _, model = pinocchio_biped(path, imported.frozen)
    data = model.createData()
    E = permutation(robot, imported, model)
    Pe = np.zeros((robot.tree.ne, robot.tree.ne))
    Pe[:3, :3] = np.diag([1.0, -1.0, 1.0])
    Pe[3:, 3:] = robot._relabel_matrix

    def accel(qe, ve):
        a = pin.aba(model, data, E @ qe, E @ ve, np.zeros(model.nv))
        return E.T @ a

    rng = np.random.default_rng(4)
    for _ in range(3):
        qe, ve = rng.normal(size=robot.tree.ne) * 0.5, rng.normal(size=robot.tree.ne)
        assert_close(accel(Pe @ qe, Pe @ ve), Pe @ accel(qe, ve), 1e-9)


# -- what the import makes of the biped -------------------------------------------------------


def urdf_elements(path):
    root = ET.parse(path).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    masses = [float(m.get("value")) for m in root.iter("mass")]
    return joints, masses


@pytest.fixture(scope="module")
def biped():
    return import_urdf(BIPED, stance_foot="r_sole", swing_foot="l_sole")


def test_biped_joint_roles_and_names(biped):
    desc = biped.description
    assert desc.name == "biped3d" and desc.base == "floating" and desc.base_link == "pelvis"
    assert desc.coordinates == COORDINATES
    assert desc.actuated == COORDINATES[3:]
    urdf = {"hip_roll": "HipRoll", "hip_pitch": "HipPitch", "knee": "Knee"}
    assert biped.renamed == {
        **{f"stance_{j}": f"R{urdf[j]}" for j in LEG_JOINTS},
        **{f"swing_{j}": f"L{urdf[j]}" for j in LEG_JOINTS},
    }
    assert sorted(biped.frozen) == ["LShoulder", "RShoulder"]
    assert [link.name for link in desc.links] == [
        "pelvis",
        "r_hip",
        "r_thigh",
        "r_shank",
        "l_hip",
        "l_thigh",
        "l_shank",
    ]  # the battery, arms and soles merged, the hips massless
    assert desc.link("r_hip").mass == 0.0 and desc.link("l_hip").mass == 0.0
    assert [(c.name, c.link) for c in desc.contacts] == [
        ("stance_foot", "r_shank"),
        ("swing_foot", "l_shank"),
    ]
    for joint in desc.joints:  # physical axes in the base frame, despite the rotated hips
        expected = [1.0, 0.0, 0.0] if joint.name.endswith("roll") else [0.0, 1.0, 0.0]
        np.testing.assert_allclose(joint.axis, expected, atol=1e-15)
    # The sole offset in the shank frame (the knee frame pitches back what the hip pitch
    # frame added, so the shank frame is parallel to the pelvis at q = 0).
    np.testing.assert_allclose(desc.contact("stance_foot").point, [0.02, -0.004, -0.38], atol=1e-15)
    mirror = np.diag([1.0, -1.0, 1.0])
    np.testing.assert_array_equal(
        mirror @ desc.contact("stance_foot").point, desc.contact("swing_foot").point
    )


def test_biped_relabel_signs(biped, tmp_path):
    relabel = biped.description.relabel
    assert relabel["torso_yaw"] == (-1.0, "torso_yaw")
    assert relabel["torso_roll"] == (-1.0, "torso_roll")
    assert relabel["torso_pitch"] == (1.0, "torso_pitch")
    for role in LEG_JOINTS:
        sign = -1.0 if role.endswith("roll") else 1.0
        assert relabel[f"stance_{role}"] == (sign, f"swing_{role}")
        assert relabel[f"swing_{role}"] == (sign, f"stance_{role}")
    assert biped.signs == dict.fromkeys(COORDINATES[3:], 1.0)
    # Reversed URDF axes: the same model, with those joints' coordinates of the other sign.
    flipped = import_urdf(variant(tmp_path, "flipped"), stance_foot="r_sole", swing_foot="l_sole")
    assert flipped.signs == {**biped.signs, "stance_knee": -1.0, "swing_hip_roll": -1.0}
    assert flipped.description.relabel == relabel
    for a, b in zip(flipped.description.joints, biped.description.joints, strict=True):
        np.testing.assert_allclose(a.axis, b.axis, atol=1e-15)
        np.testing.assert_array_equal(a.origin, b.origin)
    limits = {j.name: (j.lower, j.upper) for j in flipped.description.joints}
    # Physical ranges unchanged: URDF [-2.3, 0] about −y is [0, 2.3] about +y.
    assert limits["stance_knee"] == (0.0, 2.3)
    assert limits["swing_hip_roll"] == (-0.35, 0.5)  # URDF [-0.5, 0.35] about +x, sign −1


def test_biped_sensors(biped):
    desc = biped.description
    assert list(desc.sensors) == ["imu15"]
    assert desc.sensor_links("imu15") == ("pelvis", "r_thigh", "l_thigh", "r_shank", "l_shank")
    assert desc.sensors["imu15"] == desc.imu_channels(desc.sensor_links("imu15"))
    chosen = import_urdf(BIPED, stance_foot="r_sole", swing_foot="l_sole", imu=("pelvis",))
    assert chosen.description.sensors == {"imu3": ("pelvis.yaw", "pelvis.roll", "pelvis.pitch")}
    with pytest.raises(DescriptionError, match=r"imu: 'battery'.*merged into 'pelvis'"):
        import_urdf(BIPED, stance_foot="r_sole", swing_foot="l_sole", imu=("battery",))


def test_biped_limits(biped):
    joints, _ = urdf_elements(BIPED)
    for joint in biped.description.joints:
        limit = joints[biped.renamed[joint.name]].find("limit")
        assert biped.signs[joint.name] == 1.0
        assert joint.lower == float(limit.get("lower"))
        assert joint.upper == float(limit.get("upper"))
        assert joint.effort == float(limit.get("effort"))
    knee = next(j for j in biped.description.joints if j.name == "stance_knee")
    assert (knee.lower, knee.upper, knee.effort) == (0.0, 2.3, 150.0)
    roll = next(j for j in biped.description.joints if j.name == "stance_hip_roll")
    assert (roll.lower, roll.upper, roll.effort) == (-0.5, 0.35, 85.0)  # RHipRoll's


def test_biped_mass_properties(biped):
    """Masses, centres of mass and inertias of the merged bodies equal Pinocchio's (which
    merges fixed links, and here the locked arms, into their joint's body), turned into the
    model's link frames (parallel to the base at q = 0)."""
    _, masses = urdf_elements(BIPED)
    desc = biped.description
    assert len(masses) == 8  # pelvis, battery, two arms, thighs and shanks
    assert desc.total_mass == pytest.approx(sum(masses), rel=1e-14)
    assert desc.total_mass == pytest.approx(24.7, rel=1e-14)
    full, model = pinocchio_biped(BIPED, biped.frozen)
    assert desc.total_mass == pytest.approx(pin.computeTotalMass(full), rel=1e-14)
    assert desc.link("pelvis").mass == pytest.approx(9.0 + 2.5 + 2 * 1.5, rel=1e-14)
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    moved_by = {j.child: biped.renamed[j.name] for j in desc.joints}
    for link in desc.links:
        joint = model.getJointId(moved_by.get(link.name, "root_joint"))
        inertia, R = model.inertias[joint], data.oMi[joint].rotation
        assert link.mass == pytest.approx(inertia.mass, rel=1e-14, abs=0), link.name
        if link.mass == 0:
            assert link.name in ("r_hip", "l_hip")
            continue
        np.testing.assert_allclose(link.com, R @ inertia.lever, rtol=0, atol=1e-15)
        np.testing.assert_allclose(link.inertia, R @ inertia.inertia @ R.T, rtol=0, atol=1e-15)
    assert desc.link("pelvis").com[1] == 0.0


def test_floating_root_joint_is_removed(biped, tmp_path):
    text = BIPED.read_text().replace(
        '<robot name="biped3d">',
        '<robot name="biped3d">\n  <link name="world"/>\n'
        '  <joint name="float" type="floating">\n    <parent link="world"/>\n'
        '    <child link="pelvis"/>\n  </joint>',
    )
    path = tmp_path / "floating.urdf"
    path.write_text(text)
    imported = import_urdf(path, stance_foot="r_sole", swing_foot="l_sole")
    assert imported.description.base_link == "pelvis"
    assert imported.description.coordinates == COORDINATES
    a, b = Robot(imported.description), Robot(biped.description)
    q = random_states(a.nq, 1, seed=6)[0][: a.nq]
    np.testing.assert_array_equal(a.mass_matrix(q), b.mass_matrix(q))


def test_planar_import_of_a_3d_biped_is_refused():
    with pytest.raises(DescriptionError, match=r"planar model's joints turn about y.*HipRoll"):
        import_urdf(BIPED, stance_foot="r_sole", swing_foot="l_sole", base="planar")


# -- bad URDFs ---------------------------------------------------------------------------------

TEXT = BIPED.read_text()
BAD = {
    "not_xml": ("this is not a URDF", "not well-formed XML"),
    "not_a_robot": ('<?xml version="1.0"?>\n<model/>', "not a readable URDF"),
    "mimic": (
        edit(
            TEXT,
            '<joint name="LShoulder"',
            "  </joint>",
            '  <mimic joint="RShoulder" multiplier="1" offset="0"/>\n  </joint>',
        ),
        "joint 'LShoulder': mimic joints are not supported",
    ),
    "loop": (
        TEXT.replace(
            "</robot>",
            '  <joint name="strap" type="fixed">\n'
            '    <parent link="battery"/>\n    <child link="l_upper_arm"/>\n'
            "  </joint>\n</robot>",
        ),
        "joint 'strap': closes a loop: link 'l_upper_arm' has two parents",
    ),
    "planar_joint": (
        edit(TEXT, '<joint name="LShoulder"', 'type="revolute"', 'type="planar"'),
        "joint 'LShoulder': type 'planar' is not supported",
    ),
    "unpairable": (
        edit(TEXT, '<joint name="RKnee"', 'type="revolute"', 'type="fixed"'),
        r"mirror: cannot pair the leg joints \['LKnee'\]",
    ),
    "asymmetric_shank": (
        edit(TEXT, '<link name="r_shank"', '<mass value="1.9"/>', '<mass value="1.95"/>'),
        r"legs \('RKnee' and 'LKnee'\): moving masses 1.95 and 1.9 kg differ",
    ),
    "asymmetric_base": (
        edit(TEXT, '<joint name="battery_mount"', 'xyz="-0.08 0 0.15"', 'xyz="-0.08 0.01 0.15"'),
        "link 'pelvis': the base is not symmetric",
    ),
    "massless_leaf": (
        edit(
            edit(TEXT, '<joint name="r_sole_fixed"', 'type="fixed"', 'type="revolute"'),
            '<joint name="l_sole_fixed"',
            'type="fixed"',
            'type="revolute"',
        ),
        "link 'r_sole': a moving leaf without mass",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_urdfs_are_refused(case, tmp_path):
    text, message = BAD[case]
    path = tmp_path / f"{case}.urdf"
    path.write_text(text)
    with pytest.raises(DescriptionError, match=message) as info:
        import_urdf(path, stance_foot="r_sole", swing_foot="l_sole")
    assert str(info.value).startswith(str(path))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("stance", "swing", "message"),
    [
        ("l_toe", "r_sole", "stance_foot: no link or frame 'l_toe' below the base 'pelvis'"),
        (
            "l_sole",
            "l_shank",
            r"feet: the two feet share the joints \['LHipPitch', 'LHipRoll', "
            r"'LKnee'\]",
        ),
        ("r_sole:1,2", "l_sole", "stance_foot: foot 'r_sole:1,2': expected FRAME or FRAME:x,y,z"),
    ],
)
def test_bad_feet_are_refused(stance, swing, message):
    with pytest.raises(DescriptionError, match=message):
        import_urdf(BIPED, stance_foot=stance, swing_foot=swing)


def test_default_feet_are_the_soles_left_in_stance():
    imported = import_urdf(BIPED)
    assert [(c.name, c.link) for c in imported.description.contacts] == [
        ("stance_foot", "l_shank"),
        ("swing_foot", "r_shank"),
    ]
    assert imported.renamed["stance_knee"] == "LKnee"
    np.testing.assert_allclose(
        imported.description.contact("stance_foot").point, [0.02, 0.004, -0.38], atol=1e-15
    )


# -- gaps a review found in the importer, now closed -----------------------------------------

MALFORMED = {
    # lxml's recovering parser (yourdfpy's fallback) reads the unquoted attributes as
    # absent, and yourdfpy's default inertia (identity) replaces the battery's.
    "unquoted_attribute": TEXT.replace('<inertia ixx="0.006"', "<inertia ixx=0.006", 1),
    "truncated": TEXT.replace("</robot>", ""),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_xml_is_refused(case, tmp_path):
    path = tmp_path / f"{case}.urdf"
    path.write_text(MALFORMED[case])
    with pytest.raises(DescriptionError, match="not well-formed XML"):
        import_urdf(path, stance_foot="r_sole", swing_foot="l_sole")


@pytest.mark.parametrize(
    ("stance", "swing"),
    [("r_sole:0,0.05,0", "l_sole:0,0.05,0"), ("r_sole:0.1,0,0", "l_sole")],
)
def test_feet_that_are_not_mirror_images_are_refused(stance, swing):
    """The relabelled one-step model is the robot only if the feet are mirror images too."""
    with pytest.raises(DescriptionError, match="feet"):
        import_urdf(BIPED, stance_foot=stance, swing_foot=swing)


@pytest.mark.parametrize(
    "name", [n for n in models.ROBOTS if models.robot_description(n).base != "planar"]
)
def test_default_feet_of_an_export_keep_its_stance_leg(name, tmp_path):
    shipped = models.load(name)
    path = tmp_path / f"{name}.urdf"
    path.write_text(shipped.to_urdf())
    imported = import_urdf(path)  # as models.load("robot.urdf") does
    assert imported.renamed == {j.name: j.name for j in shipped.desc.joints}


@pytest.mark.parametrize(
    ("anchors", "old", "new", "message"),
    [
        (('<joint name="LKnee"', '<joint name="RKnee"'), '<axis xyz="0 1 0"/>',
         '<axis xyz="0.1 1 0"/>', "are not mirror images"),  # same tilt on both: no mirror
        (('<joint name="RKnee"',), 'upper="2.3"', 'upper="1.0"', "limits differ"),
    ],
)  # fmt: skip
def test_legs_that_mirror_only_up_to_sign_or_limits_are_refused(anchors, old, new, message,
                                                                tmp_path):  # fmt: skip
    text = BIPED.read_text()
    for anchor in anchors:
        text = edit(text, anchor, old, new)
    path = tmp_path / "lopsided.urdf"
    path.write_text(text)
    with pytest.raises(DescriptionError, match=message):
        import_urdf(path, stance_foot="r_sole", swing_foot="l_sole")
