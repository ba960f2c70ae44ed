"""Numbers and lists printed in the paper, in one place, for comparison (never for tuning).

Shen, Tang, Ye, Zhang, "Geometric error modeling and source error identification
methodology for a serial-parallel hybrid kinematic machining unit with five axis",
Robotica (2024).  Only the text and equations survived; tables and figures are lost.
"""

from __future__ import annotations

WORKSPACE_RANGES = {
    "psi_deg": (-40.0, 40.0),
    "theta_deg": (-52.0, 52.0),
    "x_m": (-0.10, 0.10),
    "y_m": (-0.17, 0.17),
    "z_m": (0.05, 0.54),
}
"""Sec 3, text next to Figure 3."""

WORKING_PLANES_M = (0.15, 0.25, 0.35)
"""Sec 3: the typical working planes z0."""

ORIENTATION_GRID_DEG = 40.0
"""Sec 3: psi and theta of the orientation workspace study are within +-40 deg."""

TYPICAL_POSE = {"psi_deg": 10.0, "theta_deg": 20.0, "x_m": 0.05, "y_m": 0.07, "z_m": 0.26}
"""Sec 4.1-4.2, the pose of Tables V-VII."""

BASE_HEIGHT_M = 0.85
"""The constant of Eq (2)."""

CEI = {
    "orientation": {"sigma_T_um": {"mean": 201.6, "max": 384.1}, "sigma_R_deg": {"mean": 0.048, "max": 0.11}},
    "position": {"sigma_T_um": {"mean": 186.7, "max": 209.6}, "sigma_R_deg": {"mean": 0.036, "max": 0.041}},
}
"""Sec 3, Figures 4-5: average and maximum of the composite error indices (Eq 25)."""

N_SOURCE_ERRORS = 89
N_ZERO_OFFSETS = 5
ERRORS_PER_LIMB = {"1": 24, "2": 24, "3": 25, "4": 16}
"""Eqs (13)-(15): source errors of each PRU limb, the PRS limb and the gantries."""

COUNTS_PROJECTION = {"noncompensable": 57, "compensable": 32}
"""Eq (26)."""
COUNTS_MODIFIED = {"noncompensable": 39, "compensable": 50, "additional": 18}
"""Eq (28) and Sec 4.3."""

COMPENSATION_IMPROVEMENT_PCT = {
    "orientation": {"sigma_T": {"mean": 55.6, "max": 24.7}},
    "position": {"sigma_R": {"mean": 42.3, "max": 35.5}},
}
"""Sec 4.3, Tables VIII-IX: reduction of the residual by the modified method over the projection method."""

CONCLUSION_IMPROVEMENT_PCT = {"orientation": {"sigma_T": 55.6, "sigma_R": 68.0},
                              "position": {"sigma_T": 27.7, "sigma_R": 42.3}}
"""Sec 5 (3): the averages as the conclusions state them."""


def _names(text: str) -> tuple[str, ...]:
    return tuple(text.split())


EQ26_NONCOMPENSABLE = _names("""
dx_1_1 dtheta_1_1 dphi_1_1 dpsi_1_2 dphi_1_2 dz_1_3 dpsi_1_3 dtheta_1_3 dz_1_4 dpsi_1_4 dx_1_5 dz_1_5 dpsi_1_5 dphi_1_5
dx_2_1 dtheta_2_1 dphi_2_1 dpsi_2_2 dphi_2_2 dz_2_3 dpsi_2_3 dtheta_2_3 dz_2_4 dpsi_2_4 dx_2_5 dz_2_5 dpsi_2_5 dphi_2_5
dy_3_1 dpsi_3_1 dphi_3_1 dpsi_3_2 dphi_3_2 dz_3_3 dpsi_3_3 dx_3_4 dpsi_3_4 dx_3_5 dz_3_5 dpsi_3_5 dx_3_6
dy_3_6 dz_3_6 dtheta_3_6 dphi_3_6 dz_4_1 dpsi_4_1 dtheta_4_1 dphi_4_1 dx_4_2 dpsi_4_2 dtheta_4_2 dphi_4_2 dx_4_3
dpsi_4_3 dtheta_4_3 dphi_4_3
""")
"""Eq (26), delta epsilon_1: noncompensable by the projection method (57)."""

EQ26_COMPENSABLE = _names("""
dy_1_1 dz_1_1 dpsi_1_1 dx_1_2 dtheta_1_2 dx_1_3 dphi_1_3 dx_1_4 dy_1_5 dtheta_1_5 dy_2_1 dz_2_1 dpsi_2_1 dx_2_2
dtheta_2_2 dx_2_3 dphi_2_3 dx_2_4 dy_2_5 dtheta_2_5 dx_3_1 dz_3_1 dtheta_3_1 dx_3_2 dtheta_3_2 dx_3_3 dz_3_4 dpsi_3_6
dx_4_1 dy_4_1 dy_4_2 dy_4_3
""")
"""Eq (26), delta epsilon_2: compensable by the projection method (32)."""

EQ28_NONCOMPENSABLE = _names("""
dtheta_1_1 dphi_1_1 dpsi_1_2 dphi_1_2 dpsi_1_3 dtheta_1_3 dpsi_1_4 dtheta_1_5 dphi_1_5 dx_2_1-dx_1_1 dtheta_2_1
dphi_2_1 dpsi_2_2 dphi_2_2 dz_2_3-dz_1_3 dpsi_2_3 dtheta_2_3 dz_2_4-dz_1_4 dpsi_2_4 dx_2_5-dx_1_5 dz_2_5-dz_1_5
dtheta_2_5 dphi_2_5 dpsi_3_1 dphi_3_1 dpsi_3_2 dphi_3_2 dpsi_3_3 dpsi_3_4 dpsi_3_5 dpsi_3_6 dtheta_3_6
dphi_3_6 dtheta_4_1 dphi_4_1 dpsi_4_2 dtheta_4_2 dpsi_4_3 dphi_4_3
""")
"""Eq (28), delta epsilon'_1: noncompensable after the modified method (39; combined errors
``dx'_i = dx_2_i - dx_1_i`` and ``dz'_i`` written as differences)."""

EQ28_COMPENSABLE = _names("""
dx_1_1 dy_1_1 dz_1_1 dpsi_1_1 dx_1_2 dtheta_1_2 dx_1_3 dz_1_3 dphi_1_3 dx_1_4 dz_1_4 dx_1_5 dy_1_5 dz_1_5 dpsi_1_5
dy_2_1 dz_2_1 dpsi_2_1 dx_2_2 dtheta_2_2 dx_2_3 dphi_2_3 dx_2_4 dz_2_5 dpsi_2_5 dx_3_1 dy_3_1 dz_3_1 dtheta_3_1
dx_3_2 dtheta_3_2 dx_3_3 dz_3_3 dx_3_4 dz_3_4 dx_3_5 dz_3_5 dx_3_6 dy_3_6 dz_3_6 dx_4_1 dy_4_1 dz_4_1 dpsi_4_1
dx_4_2 dy_4_2 dphi_4_2 dx_4_3 dy_4_3 dtheta_4_3
""")
"""Eq (28), delta epsilon'_2: compensable after the modified method (50)."""

SERIAL_TRANSFORMABLE = _names("dz_4_1 dx_4_2 dx_4_3 dpsi_4_1 dphi_4_2 dtheta_4_3")
"""Sec 4.1: serial errors found transformable (compensable through the parallel module)."""

PARALLEL_TRANSFORMABLE = _names("dy_3_1 dz_3_3 dx_3_4 dx_3_5 dy_3_5 dx_3_6 dy_3_6 dz_3_6")
"""Sec 4.2: limb-3 errors found transformable (``dy_3_5`` is not in Eq 14; see docs/architecture.md, section 4)."""

PARTNER_TRANSFORMABLE = _names("dx_1_1 dz_1_3 dz_1_4 dx_1_5 dz_1_5")
"""Sec 4.2: limb-1 errors made compensable, leaving the difference with limb 2 noncompensable."""


KNOWN_INCONSISTENCIES = {
    ("projection", "dpsi_1_5"): "dpsi_1_5 / dtheta_1_5 swap classes between Eq 26 and Eq 28",
    ("projection", "dtheta_1_5"): "dpsi_1_5 / dtheta_1_5 swap classes between Eq 26 and Eq 28",
    ("modified", "dpsi_1_5"): "dpsi_1_5 / dtheta_1_5 swap classes between Eq 26 and Eq 28",
    ("modified", "dtheta_1_5"): "dpsi_1_5 / dtheta_1_5 swap classes between Eq 26 and Eq 28",
    ("projection", "dy_2_5"): "limb 2's compensable dy_2_5, dtheta_2_5 of Eq 26 become dz_2_5, dpsi_2_5 in Eq 28",
    ("projection", "dtheta_2_5"): "limb 2's compensable dy_2_5, dtheta_2_5 of Eq 26 become dz_2_5, dpsi_2_5 in Eq 28",
    ("modified", "dz_2_5"): "limb 2's compensable dy_2_5, dtheta_2_5 of Eq 26 become dz_2_5, dpsi_2_5 in Eq 28",
    ("modified", "dy_2_5"): "Eq 28 omits dy_2_5 and lists dz_2_5 twice (compensable, and inside dz'_5)",
    ("modified", "dpsi_2_5"): "limb 2's compensable dy_2_5, dtheta_2_5 of Eq 26 become dz_2_5, dpsi_2_5 in Eq 28",
    ("modified", "dpsi_3_6"): "dpsi_3_6 is compensable in Eq 26 and noncompensable in Eq 28, though no step removes "
                              "a compensable error",
    ("modified", "dz_3_5"): "Sec 4.2 names dy_3_5, which Eq 14 does not have (dz_3_5 fits the count of 18)",
}
"""Inconsistencies of the paper's own lists (docs/architecture.md, section 4), keyed by (method, error)."""


def applies_to(machine) -> bool:
    """Whether ``machine`` has the paper's 2PRU-PRS layout, so that the paper's values (its ranges,
    indices, counts and lists of errors) can stand beside ours."""
    return machine.classic and machine.reference_dimensions() is not None
