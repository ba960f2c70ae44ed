"""The parallel head as data: joint types, limbs as joint chains, and their kinematics.

* :mod:`~hkmu.head.joints`: the joint types (P, R, U, S), one small unit each;
* :mod:`~hkmu.head.topology`: :class:`Head` and :class:`Limb`, read from ``[[head.limbs]]``;
* :mod:`~hkmu.head.chains`: loop closure, inverse and forward kinematics of any head;
* :mod:`~hkmu.head.mobility`: the screw system of the head: mobility, wrenches, the checks on load.
"""

from hkmu.head.joints import JOINT_TYPES, Joint
from hkmu.head.topology import Head, Limb

__all__ = ["JOINT_TYPES", "Head", "Joint", "Limb"]
