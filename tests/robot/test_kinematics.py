"""pytorch-kinematics on the iiwa MJCF, checked against MuJoCo's own Jacobians."""

import importlib

import mujoco
import numpy as np
import pytest
import torch

from torchmosaic.robot import kinematics as kin
from torchmosaic.robot.scene import ARM_FILE, ARM_JOINTS, TORQUE_LIMITS


@pytest.fixture(scope="module")
def arm():
    model = mujoco.MjModel.from_xml_path(str(ARM_FILE))
    return model, mujoco.MjData(model), kin.ArmKinematics()


def _random_configs(model, n, seed):
    rng = np.random.default_rng(seed)
    ranges = np.array([model.joint(j).range for j in ARM_JOINTS])
    return rng.uniform(ranges[:, 0], ranges[:, 1], size=(n, 7))


def _set(model, data, q):
    data.qpos[:] = 0.0
    data.qpos[[model.joint(j).qposadr[0] for j in ARM_JOINTS]] = q
    mujoco.mj_forward(model, data)


def test_joint_type_map_fix_works_where_it_is_needed():
    import pytorch_kinematics as pk
    import pytorch_kinematics.mjcf as pk_mjcf

    xml = ARM_FILE.read_text()
    importlib.reload(pk_mjcf)  # the library as shipped, without the fix
    try:  # mujoco 4.x gives np.int32 joint types (KeyError); the oldest admitted 3.3.6 does
        pk_mjcf.build_serial_chain_from_mjcf(xml, "grasp_site")  # not: any other error fails
    except KeyError:
        pass
    kin.fix_joint_type_map()
    chain = pk.mjcf.build_serial_chain_from_mjcf(xml, "grasp_site")
    assert tuple(chain.get_joint_parameter_names()) == ARM_JOINTS
    assert all(isinstance(k, int) for k in pk_mjcf.JOINT_TYPE_MAP)


def test_jacobian_matches_mj_jacsite(arm):
    model, data, kinematics = arm
    site = model.site("grasp_site").id
    dofs = [model.joint(j).dofadr[0] for j in ARM_JOINTS]
    configs = _random_configs(model, 50, seed=1)
    batched = kinematics.jacobian(torch.as_tensor(configs)).numpy()  # (50, 6, 7)
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    worst = 0.0
    for q, jac in zip(configs, batched):
        _set(model, data, q)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        reference = np.vstack([jacp[:, dofs], jacr[:, dofs]])
        worst = max(worst, np.abs(jac - reference).max())
        np.testing.assert_allclose(kinematics.jacobian(q).numpy(), jac, atol=1e-12)
    assert worst < 1e-6, worst


def test_forward_kinematics_matches_mujoco(arm):
    model, data, kinematics = arm
    site = model.site("grasp_site").id
    for q in _random_configs(model, 10, seed=2):
        _set(model, data, q)
        pose = kinematics.chain.forward_kinematics(torch.as_tensor(q)).get_matrix()[0].numpy()
        np.testing.assert_allclose(pose[:3, 3], data.site_xpos[site], atol=1e-9)
        np.testing.assert_allclose(pose[:3, :3], data.site_xmat[site].reshape(3, 3), atol=1e-9)


def test_transpose_mapping_matches_mj_applyft(arm):
    model, data, kinematics = arm
    site = model.site("grasp_site").id
    hand = model.body("hand").id
    dofs = [model.joint(j).dofadr[0] for j in ARM_JOINTS]
    rng = np.random.default_rng(3)
    for q in _random_configs(model, 20, seed=4):
        _set(model, data, q)
        force, torque = rng.normal(size=3) * 20, rng.normal(size=3) * 2
        qfrc = np.zeros(model.nv)
        mujoco.mj_applyFT(model, data, force, torque, data.site_xpos[site].copy(), hand, qfrc)
        tau = kinematics.wrench_to_torques(q, np.concatenate([force, torque])).numpy()
        np.testing.assert_allclose(tau, qfrc[dofs], atol=1e-9, rtol=0)


def test_clamps_count_each_joint():
    counter = kin.ClampCounter()
    tau = np.array([400.0, -10.0, 0.0, -200.0, 0.0, 41.0, -39.0])
    out = kin.clamp_torques(tau, TORQUE_LIMITS, counter)
    np.testing.assert_array_equal(out, [320.0, -10.0, 0.0, -176.0, 0.0, 40.0, -39.0])
    np.testing.assert_array_equal(counter.joints, [1, 0, 0, 1, 0, 1, 0])
    kin.clamp_torques(tau, TORQUE_LIMITS, counter)
    assert counter.total == 6


def test_mapper_caps_torque_and_clamps(arm):
    model, data, kinematics = arm
    q = _random_configs(model, 1, seed=5)[0]
    mapper = kin.CapTorqueMapper(kinematics, TORQUE_LIMITS, stiffness=0.0, damping=0.0)
    tau = mapper(q, np.zeros(7), q, 2.0, np.zeros(7))
    _set(model, data, q)
    qfrc = np.zeros(model.nv)
    site = model.site("grasp_site").id
    mujoco.mj_applyFT(model, data, np.zeros(3), np.array([0, 0, 2.0]),
                      data.site_xpos[site].copy(), model.body("hand").id, qfrc)
    np.testing.assert_allclose(tau, qfrc[:7], atol=1e-9)
    assert mapper.counter.total == 0
    tau = mapper(q, np.zeros(7), q, 500.0, np.zeros(7))
    assert np.all(np.abs(tau) <= TORQUE_LIMITS) and mapper.counter.total >= 1
