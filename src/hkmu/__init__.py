"""hkmu: geometric accuracy of serial-parallel hybrid kinematic machining units.

Reference implementation of Shen, Tang, Ye, Zhang (Robotica 2024), "Geometric error
modeling and source error identification methodology for a serial-parallel hybrid
kinematic machining unit with five axis", for its 2PRU-PRS + XY-gantry unit and for
machines of the same class.

Quick API::

    import hkmu
    m = hkmu.load_machine()                      # the shipped reference machine
    ik = hkmu.inverse_kinematics(m, [0.17, 0.35, 0.05, 0.07, 0.26])
    ik.d                                         # d1..d5 in metres
"""

__version__ = "0.1.0"

from hkmu.geometry.kinematics import forward_kinematics_parallel, inverse_kinematics, platform_pose  # noqa: E402
from hkmu.geometry.machine import Machine, MachineFileError  # noqa: E402
from hkmu.geometry.machine_file import load_machine
from hkmu.geometry.workspace import scan_workspace  # noqa: E402
from hkmu.model.errors import ErrorModel, source_errors  # noqa: E402

__all__ = [
    "ErrorModel",
    "source_errors",
    "Machine",
    "MachineFileError",
    "load_machine",
    "inverse_kinematics",
    "forward_kinematics_parallel",
    "platform_pose",
    "scan_workspace",
]
