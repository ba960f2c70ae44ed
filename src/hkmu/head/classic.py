"""Files of the original format (``[[limbs]]`` of P-R-U / P-R-S limbs) as heads of joint chains.

Such a limb -- an actuated slider at ``A`` along ``s``, an R joint on the carriage, a link of
length ``a``, a U or S joint at the platform point ``B`` -- becomes the joints P, R, U (or S) at
the home pose of the closed-form kinematics (:func:`hkmu.geometry.kinematics.home_pose`: no tilt, limb 1
at mid stroke): P at ``A`` along ``s`` (its value the slider's ``d``), R at the carriage point
``M`` about ``s_R``, U at ``B`` about ``s_R`` then the platform axis ``R u``, or S at ``B`` split
along the link, ``(R u) x link`` and ``R u`` -- the axes and frames of the closed-form path, so
that the two paths give the same kinematics and the same error model.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hkmu.head.joints import Joint, spherical_axes
from hkmu.head.topology import Head, Limb

if TYPE_CHECKING:
    from hkmu.geometry.machine import Machine


def head_from_classic(machine: Machine) -> Head:
    """The head of a machine read from ``[[limbs]]`` (the closed-form class), as joint chains."""
    from hkmu.geometry.kinematics import LimbState, home_pose, inverse_kinematics

    ik = inverse_kinematics(machine, home_pose(machine), check=False)
    st = ik.state
    assert isinstance(st, LimbState), "a file of [[limbs]] has the closed-form kinematics"
    R0, p0 = st.R, st.p
    jl = machine.limits
    limbs = []
    for k, lb in enumerate(machine.limbs):
        M, B, link = st.M[k], st.B[k], st.link[k]
        u = R0 @ lb.platform_axis
        joints = [Joint(type="P", point=lb.base_point.copy(), axes=lb.slider_axis[None].copy(), actuated=True,
                        limits=tuple(lb.stroke), value_home=float(st.d[k])),
                  Joint(type="R", point=M, axes=lb.revolute_axis[None].copy(), actuated=False,
                        limits=(jl.revolute,))]
        if lb.joints == "PRU":
            joints.append(Joint(type="U", point=B, axes=np.stack([lb.revolute_axis, u]), actuated=False,
                                limits=tuple(jl.universal)))
        else:
            joints.append(Joint(type="S", point=B, axes=spherical_axes(link, u), actuated=False,
                                limits=(jl.spherical,), stud=link))
        limbs.append(Limb(name=lb.name, joints=tuple(joints), last_frame_x=lb.last_frame_x, errors=lb.errors))
    phi0 = float(np.arctan2(R0[1, 0], R0[0, 0]))
    couple = float(np.mean([np.linalg.norm(lb.platform_point) for lb in machine.limbs]))
    return Head(limbs=tuple(limbs), home_z=float(p0[2]), couple_length=couple,
                home_parasitic=np.array([p0[0], p0[1], phi0]))
