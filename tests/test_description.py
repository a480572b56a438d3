"""Description files: valid ones load, malformed ones name the file, field and expectation."""

import copy

import numpy as np
import pytest

from hybridstab.models.description import DescriptionError, load_file, parse
from toy_robot import toy_biped


def test_toy_description_loads():
    desc = parse(toy_biped(), "toy.toml")
    assert desc.coordinates[:3] == ("torso_yaw", "torso_roll", "torso_pitch")
    assert len(desc.coordinates) == 9 and len(desc.actuated) == 6
    assert desc.total_mass == pytest.approx(50.0)
    assert desc.relabel["stance_hip_roll"] == (-1.0, "swing_hip_roll")


def broken(edit):
    data = copy.deepcopy(toy_biped())
    edit(data)
    return data


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda d: d["link"][2].pop("mass"),
            r"toy.toml: link\[2\].mass: expected a number \(missing\)",
        ),
        (
            lambda d: d["link"][2].update(mass=-1.0),
            r"link\[2\].mass: expected a non-negative number",
        ),
        (
            lambda d: d["link"][0].update(inertia=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]),
            r"link\[0\].inertia: expected a positive definite matrix",
        ),
        (
            lambda d: d["link"][0].update(inertia=[[1, 0, 0], [0, 1, 0], [0, 0, 5]]),
            r"link\[0\].inertia: expected principal moments satisfying the triangle inequality",
        ),
        (
            lambda d: d["link"][1].update(inertia=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
            r"link\[1\].inertia: expected zero inertia for a massless link",
        ),
        (
            lambda d: d["link"][0].update(com=[0, 1]),
            r"link\[0\].com: expected a list of 3 finite numbers",
        ),
        (
            lambda d: d["joint"][0].update(parent="pelvis"),
            r"joint\[0\].parent: expected a known link",
        ),
        (lambda d: d["link"][3].update(name="torso"), r"link\[3\].name: expected a unique name"),
        (
            lambda d: d["joint"][1].update(name="stance_hip_roll"),
            r"joint\[1\].name: expected a unique",
        ),
        (
            lambda d: d["joint"][0].update(axis=[1, 1, 0]),
            r"joint\[0\].axis: expected a unit vector",
        ),
        (lambda d: d["joint"][0].update(type="ball"), r"joint\[0\].type: expected 'revolute'"),
        (lambda d: d["model"].update(base="hovering"), r"model.base: expected one of"),
        (
            lambda d: d["model"].update(base_link="head"),
            r"model.base_link: expected one of the links",
        ),
        (
            lambda d: d["relabel"].pop("swing_knee"),
            r"relabel: expected an entry for every coordinate",
        ),
        (
            lambda d: d["relabel"].update(swing_knee="stance_hip_pitch"),
            r"relabel: expected a signed permutation",
        ),
        (
            lambda d: d["contact"][0].update(link="foot"),
            r"contact\[0\].link: expected a known link",
        ),
        (
            lambda d: d["joint"].insert(0, d["joint"].pop(2)),
            r"joint\[0\].parent: expected a link already attached",
        ),
        (
            lambda d: d["sensors"]["imu15"].update(links=["torso", "arm"]),
            r"sensors.imu15.links\[1\]",
        ),
        (
            lambda d: d["link"][0].update(com=[0, float("nan"), 0]),
            r"link\[0\].com: expected a list of 3 finite",
        ),
        (lambda d: d["joint"][2].update(actuate=True), r"joint\[2\].actuate: expected one of"),
        (lambda d: d.update(joints=[]), r"joints: expected one of the fields"),
        (lambda d: d["model"].update(gravty=9.8), r"model.gravty: expected one of the fields"),
        (lambda d: d.update(sensors=["torso"]), r"sensors: expected a table of named sensor"),
        (
            lambda d: d["sensors"].update(few={"channels": ["torso.yaw", "torso.tilt"]}),
            r'sensors.few.channels\[1\]: expected "LINK.ANGLE" of a known link and an angle',
        ),
        (
            lambda d: d["sensors"].update(few={"links": ["torso"], "channels": ["torso.yaw"]}),
            r"sensors.few.channels\[3\]: expected a channel not already in the set",
        ),
        (lambda d: d["sensors"].update(few={}), r"sensors.few.links: expected a non-empty"),
        (
            lambda d: d["joint"][0].update(name="torso_yaw"),
            r"joint\[0\].name: expected a name other than",
        ),
        (
            lambda d: d["joint"][0].update(axis=[0, 0.6, 0.6]),
            r"joint\[0\].axis: expected a unit vector.*norm 0.848528",
        ),
        (
            lambda d: d["relabel"].update(
                stance_hip_pitch="swing_knee", stance_knee="swing_hip_pitch"
            ),
            r"relabel.stance_hip_pitch: expected an involution",
        ),
    ],
)
def test_malformed_descriptions_name_the_field(edit, message):
    with pytest.raises(DescriptionError, match=message):
        parse(broken(edit), "toy.toml")


def test_file_errors(tmp_path):
    with pytest.raises(DescriptionError, match="no such file"):
        load_file(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\nname = 1")
    with pytest.raises(DescriptionError, match=r"bad.toml: not valid TOML"):
        load_file(bad)
    partial = tmp_path / "partial.toml"
    partial.write_text('[model]\nname = "x"\nbase = "planar"\nbase_link = "torso"\n')
    with pytest.raises(DescriptionError, match=r"partial.toml: link: expected an array of tables"):
        load_file(partial)


def test_nearly_unit_axis_is_normalized():
    data = broken(lambda d: d["joint"][0].update(axis=[1.0 + 1e-8, 0.0, 0.0]))
    assert parse(data).joints[0].axis[0] == 1.0


def test_sensor_sets_of_single_channels_round_trip_and_mirror():
    """A sensor set of whole IMUs (``links``) or single angles (``channels``): outputs in
    channel order, written back in the form it has; the impact's relabelling pairs the
    legs' links, so a set closed under it reads the same IMUs at every step."""
    from hybridstab.models import load
    from hybridstab.models.description import to_data

    robot = load("humanoid3d")
    desc = robot.desc
    assert desc.sensors["imu15"] == desc.imu_channels(desc.sensor_links("imu15"))
    assert desc.link_mirror["stance_femur"] == "swing_femur"
    assert desc.link_mirror["swing_tibia"] == "stance_tibia"
    assert desc.link_mirror["torso"] == "torso"
    few = robot.with_sensor_set("few", ["stance_tibia.pitch", "torso.yaw"])
    assert robot.sensor_sets == ("imu15",) and few.sensor_sets == ("imu15", "few")
    x = np.random.default_rng(0).normal(scale=0.3, size=robot.n)
    full = robot.output(x)
    names = desc.sensors["imu15"]
    np.testing.assert_array_equal(
        few.output(x, "few"), full[[names.index("stance_tibia.pitch"), names.index("torso.yaw")]]
    )
    data = to_data(few.desc)["sensors"]
    assert data == {"imu15": {"links": list(desc.sensor_links("imu15"))},
                    "few": {"channels": ["stance_tibia.pitch", "torso.yaw"]}}  # fmt: skip
    assert parse(to_data(few.desc)).sensors == few.desc.sensors
    with pytest.raises(DescriptionError, match=r"sensors.bad.channels\[0\]"):
        robot.with_sensor_set("bad", ["knee.pitch"])
