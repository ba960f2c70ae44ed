"""The machine and its kinematics: the machine as data and its files, poses and the serial module,
the inverse and forward kinematics of the closed-form class, the workspace.  (A head of joint
chains has its own kinematics in :mod:`hkmu.head`.)
"""
