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

_EXPORTS = {
    "forward_kinematics_parallel": "hkmu.geometry.kinematics", "inverse_kinematics": "hkmu.geometry.kinematics",
    "platform_pose": "hkmu.geometry.kinematics", "Machine": "hkmu.geometry.machine",
    "MachineFileError": "hkmu.geometry.machine", "load_machine": "hkmu.geometry.machine_file",
    "scan_workspace": "hkmu.geometry.workspace", "ErrorModel": "hkmu.model.errors",
    "source_errors": "hkmu.model.errors",
}
"""The quick API, imported on first use (``import hkmu`` alone loads nothing: the command line starts fast)."""


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hkmu' has no attribute {name!r}")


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
