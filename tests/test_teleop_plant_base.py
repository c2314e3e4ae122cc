"""The plant's rigid base: base commands applied under the URDF velocity limits, tip pose in the world."""

import math
import os

import numpy as np

import cbr
from cbr.kinematics.wholebody import WholeBodyRobot
from teleop.nodes.plant_model import PlantOptions, TruePlant

ROBOT = "xu-simaan-7.5mm"
DT = 1e-3


def test_base_command_follows_at_the_velocity_limit_and_pose_is_world():
    desc = cbr.load_description(ROBOT)
    plant = TruePlant(desc, PlantOptions(model="circular"), log=open(os.devnull, "w"))
    whole = WholeBodyRobot.from_description(desc, model="circular", plant=True, geometry=False)
    home = whole.base.home()
    assert plant.q_base == home.tolist()
    vmax = whole.base.velocity_limit
    target = home + np.array([0.03, -0.02, 0.01, 0.5])  # far: every joint saturates its velocity
    q_cmd = [1e-3, -0.5e-3, -0.5e-3]
    for i in range(1, 11):
        q, b, p, R = plant.step(q_cmd, DT, target.tolist())
        assert np.allclose(plant.q_base, home + np.sign(target - home) * vmax * DT * i, atol=1e-15)
    T = whole.transform_world_from_tip(np.array(plant.q_base), np.array(b).reshape(1, 2))
    assert np.allclose(p, T[:3, 3], atol=1e-12) and np.allclose(R, T[:3, :3], atol=1e-12)
    for _ in range(5000):  # reaches the command and stays
        q, b, p, R = plant.step(q_cmd, DT, target.tolist())
    assert np.allclose(plant.q_base, target, atol=1e-15)
    q_before = list(plant.q_base)
    plant.step(q_cmd, DT, None)  # no base command: the base holds
    assert plant.q_base == q_before and math.isfinite(p[0])
