"""The robot in 3D in a field log (issue 10): the file carries the URDF (``/robot_description``,
an attachment), the fixed frames on ``/tf_static``, the movable joints on ``/tf`` and every joint
(wheels included) on ``/joint_states`` -- checked with public readers only: mcap + mcap_ros2 for
the file, yourdfpy for the URDF. The file's description and joint states put the tool where the
project's FK does, and so does the chain of the file's own transforms (what a TF-only viewer such
as Foxglove's 3D panel draws)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from ammr.firmware_spec import default_spec
from ammr.kinematics.arm import ArmKinematics
from ammr.kinematics.urdf import (ARM_BASE_LINK, BASE_LINK, TOOL_FRAME, arm_joint_names, spec_urdf, wheel_joint_names,
                                  wheel_link_names)
from support_recording import record_session

yourdfpy = pytest.importorskip("yourdfpy", reason="pip install yourdfpy (in the dev extras)")

SPEC = default_spec()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    s = record_session(tmp_path_factory.mktemp("3d") / "s.mcap", drive_s=2.0)
    out: dict[str, list] = {}
    with open(s.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for item in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(item.channel.topic, []).append((item.message.log_time, item.decoded_message))
        f.seek(0)
        attachments = {a.name: a for a in make_reader(f).iter_attachments()}
    return s, out, attachments


def _matrix(tr) -> np.ndarray:
    t, q = tr.translation, tr.rotation
    x, y, z, w = q.x, q.y, q.z, q.w
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def test_the_file_carries_the_urdf_once_at_the_start_and_as_an_attachment(log):
    s, msgs, attachments = log
    (first, desc), = msgs["/robot_description"]
    assert first == s.t0_ns and desc.data == spec_urdf(SPEC)
    assert attachments["robot.urdf"].data.decode() == desc.data
    assert attachments["robot.urdf"].media_type == "application/xml"
    model = yourdfpy.URDF.load(io.StringIO(desc.data), load_meshes=False)
    assert model.validate()


def test_tf_static_holds_every_fixed_joint_of_the_urdf(log):
    s, msgs, _ = log
    model = yourdfpy.URDF.load(io.StringIO(msgs["/robot_description"][0][1].data), load_meshes=False)
    fixed = {(j.parent, j.child): j for j in model.robot.joints if j.type == "fixed"}
    (t, tf), = msgs["/tf_static"]
    got = {(tr.header.frame_id, tr.child_frame_id): _matrix(tr.transform) for tr in tf.transforms}
    assert set(got) == set(fixed) and (BASE_LINK, ARM_BASE_LINK) in got
    for key, j in fixed.items():
        assert np.allclose(got[key], j.origin, atol=1e-12), key


def test_joint_states_name_every_joint_and_put_the_tool_where_the_projects_fk_does(log):
    s, msgs, _ = log
    model = yourdfpy.URDF.load(io.StringIO(msgs["/robot_description"][0][1].data), load_meshes=False)
    kin = ArmKinematics.from_spec(SPEC.robot.arm)
    names = list(arm_joint_names(SPEC.robot)) + list(wheel_joint_names(SPEC.robot))
    js = msgs["/joint_states"]
    assert len(js) > 50 and all(m.name == names for _, m in js)
    n = SPEC.robot.arm.n_joints
    worst = 0.0
    for _, m in js[:: max(1, len(js) // 60)]:
        model.update_cfg(dict(zip(m.name, m.position)))
        worst = max(worst, float(np.max(np.abs(model.get_transform(TOOL_FRAME, BASE_LINK) - kin.fk(m.position[:n])))))
    assert worst < 1e-9
    assert js[-1][1].position[:n] != js[0][1].position[:n]        # the arm moved


def test_the_files_transforms_chain_to_the_tool_where_the_projects_fk_does(log):
    """base_link -> ... -> tool0 from /tf_static and the joints' /tf alone."""
    s, msgs, _ = log
    kin = ArmKinematics.from_spec(SPEC.robot.arm)
    static = {tr.child_frame_id: (tr.header.frame_id, _matrix(tr.transform)) for tr in msgs["/tf_static"][0][1].transforms}
    q_at = {t: m.position[:SPEC.robot.arm.n_joints] for t, m in msgs["/joint_states"]}
    joint_tfs = [(t, m) for t, m in msgs["/tf"] if m.transforms[0].child_frame_id != BASE_LINK]
    assert len(joint_tfs) > 10
    period = np.diff([t for t, _ in joint_tfs])
    assert period.min() >= 0.05e9 - 1 and np.median(period) < 0.06e9          # <= 20 Hz, and at about it
    for t, m in joint_tfs:
        tree = dict(static)
        tree.update({tr.child_frame_id: (tr.header.frame_id, _matrix(tr.transform)) for tr in m.transforms})
        T, frame = np.eye(4), TOOL_FRAME
        while frame != BASE_LINK:
            parent, T_pc = tree[frame]
            T, frame = T_pc @ T, parent
        assert np.max(np.abs(T - kin.fk(q_at[t]))) < 1e-9


def test_the_wheels_turn_as_far_as_the_encoders_counted(log):
    s, msgs, _ = log
    n = SPEC.robot.arm.n_joints
    wheel_rad = np.array(msgs["/joint_states"][-1][1].position[n:])
    counts = np.zeros(4)
    for st in s.odometry:
        if msgs["/joint_states"][-1][0] >= s.t0_ns + round(st.time_s * 1e9):
            counts += st.delta_counts
    assert np.allclose(wheel_rad, counts * SPEC.robot.encoder.rad_per_count, atol=1e-9)
    assert np.all(np.abs(wheel_rad) > 0.5)        # it drove (0.4 m/s for 2 s, wheels of ~0.1 m)
    # each wheel's frame on /tf turned about its axle (+y) by its joint angle of the same instant
    angles_at = {t: m.position[n:] for t, m in msgs["/joint_states"]}
    links = wheel_link_names(SPEC.robot)
    t_tf, m_tf = [(t, m) for t, m in msgs["/tf"] if m.transforms[0].child_frame_id != BASE_LINK][-1]
    last = {tr.child_frame_id: _matrix(tr.transform) for tr in m_tf.transforms}
    for link, a in zip(links, angles_at[t_tf]):
        assert np.allclose(last[link][:3, :3], [[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                                                [-math.sin(a), 0, math.cos(a)]], atol=1e-9), link
