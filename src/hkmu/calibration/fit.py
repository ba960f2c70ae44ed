"""Kinematic calibration of a built machine from measurements (identify its errors, then correct).

A *campaign* is a set of measurement rows, each keyed by the commanded actuator values ``d``
(what the controller knows; the pose is what the machine did, and that is unknown):

* ``point``: a target at distance ``offset`` from O' along the spindle axis, its position
  (3 equations);
* ``pose``: the position of O' and the rotation vector of the platform orientation (6);
* ``distance``: the distance between a pivot on the table and the target (1).

Calibration estimates the error vector ``theta`` (89 source errors and 5 zero offsets, SI) by
nonlinear least squares on the exact model (:mod:`hkmu.model.exact`), with the linear error
map chained with each measurement model as the Jacobian (:func:`measurement_jacobian`), rows
weighted by their sigma, in scaled units ``u = theta / sigma_0`` (:mod:`hkmu.calibration.identifiability`).

* ``prior="tolerances"`` (MAP): the tolerances give the prior ``N(0, sigma_0^2)``, so errors
  the data cannot see stay near 0 with their prior spread.
* ``prior="none"``: only the base parameters (QR with column pivoting) are estimated; each
  absorbs the errors of its group, the others stay 0.
* ``frame="unknown"``: the instrument is not registered to the worktable; its 6-D transform
  ``T`` (instrument <- worktable) is estimated too, starting from a point registration
  (Kabsch), and the machine errors it absorbs are reported.

Conventions: SI inside; rows and equations in the order of the campaign; residuals are
``(measured - predicted) / sigma``; the measurement models are those of :mod:`hkmu.calibration.measurement`
(a pose row reads the rotation vector of the platform orientation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hkmu.calibration import measurement
from hkmu.calibration.motion import nominal_fk
from hkmu.core.linalg import single_threaded_blas
from hkmu.core.screws import skew, so3_exp, so3_log
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.model.errors import ErrorModel
from hkmu.model.exact import NominalMachine, exact_pose, prepare_exact

if TYPE_CHECKING:  # for the annotation only: the functions below import the module where they use it
    from hkmu.calibration.identifiability import Identifiability

KINDS = ("point", "pose", "distance")
N_EQUATIONS = {"point": 3, "pose": 6, "distance": 1}
"""Scalar equations per measurement row."""
LOSSES = ("linear", "soft_l1", "huber")
FRAMES = ("table", "unknown")
PRIORS = ("tolerances", "none")
ROBUST_SCALE = 3.0
"""Weighted residual (in sigmas) at which the robust losses start to bend."""
SLOTS = 6
"""Equations of a row are padded to this many slots: 0-2 position (or the distance in 0), 3-5 rotation."""


# ---------------------------------------------------------------------------------------
# Campaigns
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Campaign:
    """Measurement rows, SI, padded to :data:`SLOTS` equations per row.

    Attributes
    ----------
    d : ndarray (N, 5)
        Commanded actuator values d1..d5, m.
    kind : ndarray of str (N,)
        ``point``, ``pose`` or ``distance``.
    offset : ndarray (N,)
        Target distance from O' along the spindle axis, m (0 for pose rows).
    pivot : ndarray (N, 3)
        Pivot of distance rows on the table, worktable frame, m (NaN elsewhere).
    values : ndarray (N, 6)
        point ``x, y, z``; pose ``x, y, z, rx, ry, rz``; distance ``distance`` in column 0;
        NaN in unused slots.  Instrument frame (the worktable frame when registered).
    sigma_m, sigma_rad : ndarray (N,)
        Standard deviation of each length and angle equation of the row, m and rad.
    label : tuple of str
        Where each row came from (``file:row``), for reports.
    """

    d: np.ndarray
    kind: np.ndarray
    offset: np.ndarray
    pivot: np.ndarray
    values: np.ndarray
    sigma_m: np.ndarray
    sigma_rad: np.ndarray
    label: tuple = ()

    @property
    def n_rows(self) -> int:
        return int(self.d.shape[0])

    def subset(self, rows) -> Campaign:
        """The campaign restricted to ``rows`` (indices or a boolean mask)."""
        rows = np.arange(self.n_rows)[rows]
        labels = tuple(self.label[k] for k in rows) if self.label else ()
        return Campaign(d=self.d[rows], kind=self.kind[rows], offset=self.offset[rows], pivot=self.pivot[rows],
                        values=self.values[rows], sigma_m=self.sigma_m[rows], sigma_rad=self.sigma_rad[rows],
                        label=labels)

    @property
    def mask(self) -> np.ndarray:
        """Which slots of each row hold an equation, (N, 6) bool."""
        k = self.kind[:, None]
        slot = np.arange(SLOTS)[None, :]
        return (((k == "point") & (slot < 3)) | (k == "pose") | ((k == "distance") & (slot == 0)))

    @property
    def slot_sigma(self) -> np.ndarray:
        """Standard deviation of every slot, (N, 6) (rotation slots of pose rows in rad)."""
        rot = (self.kind[:, None] == "pose") & (np.arange(SLOTS)[None, :] >= 3)
        return np.where(rot, self.sigma_rad[:, None], self.sigma_m[:, None])

    @property
    def equation_row(self) -> np.ndarray:
        """Row of each equation, (m,)."""
        return np.nonzero(self.mask)[0]

    @property
    def n_equations(self) -> int:
        return int(self.mask.sum())


def concatenate(campaigns) -> Campaign:
    """One campaign from several (e.g. one per measurement file)."""
    cs = list(campaigns)
    return Campaign(**{f: np.concatenate([getattr(c, f) for c in cs]) for f in
                       ("d", "kind", "offset", "pivot", "values", "sigma_m", "sigma_rad")},
                    label=tuple(lab for c in cs for lab in c.label))


def campaign_from_measurements(measurements, sigma_m: float = 5e-6, sigma_rad: float = 1.7e-5) -> Campaign:
    """One campaign from measurement files (:class:`hkmu.calibration.measurement.Measurements`, any kinds).

    Rows that carry no ``sigma_m`` (``sigma_rad``) get the given defaults (m, rad).
    """
    parts = []
    for meas in measurements:
        N = len(meas)
        values = np.full((N, SLOTS), np.nan)
        values[:, :meas.values.shape[1]] = meas.values
        parts.append(Campaign(
            d=np.asarray(meas.d, float), kind=np.full(N, meas.kind),
            offset=np.zeros(N) if meas.offset is None else np.asarray(meas.offset, float),
            pivot=np.full((N, 3), np.nan) if meas.pivot is None else np.asarray(meas.pivot, float),
            values=values, sigma_m=np.full(N, sigma_m) if meas.sigma_m is None else np.asarray(meas.sigma_m, float),
            sigma_rad=np.full(N, sigma_rad) if meas.sigma_rad is None else np.asarray(meas.sigma_rad, float),
            label=tuple(f"{meas.source}: row {k + 1}" for k in range(N))))
    return concatenate(parts)


# ---------------------------------------------------------------------------------------
# The nominal machine at the commands, the exact built machine
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class NominalState:
    """The nominal machine at commands ``d``: poses, platform frames and the error map at O'.

    Attributes
    ----------
    poses : (N, 5)  ``(psi, theta, x0, y0, z0)`` the nominal machine reaches, rad and m.
    R : (N, 3, 3)   platform orientation (worktable axes).
    p : (N, 3)      O' in the worktable frame, m.
    J0 : (N, 6, n)  error map at O' (tool offset 0), rows (omega, v).
    ok : (N,) bool  forward kinematics converged and the pose is reachable.
    exact : NominalMachine  the exact model's nominal machine at the poses (prepared once).
    """

    poses: np.ndarray
    R: np.ndarray
    p: np.ndarray
    J0: np.ndarray
    ok: np.ndarray
    exact: NominalMachine

    def take(self, rows) -> NominalState:
        """The state at ``rows`` (indices, repeats allowed: the same commands for many machines)."""
        rows = np.asarray(rows, int)
        return NominalState(poses=self.poses[rows], R=self.R[rows], p=self.p[rows], J0=self.J0[rows],
                            ok=self.ok[rows], exact=self.exact.take(rows))


def nominal_state(model0: ErrorModel, d, guess=None) -> NominalState:
    """Nominal forward kinematics of commands ``d`` (N, 5) (:func:`hkmu.calibration.motion.nominal_fk`) and the
    error map there at O' (``model0`` has tool offset 0).  ``guess`` (N, 5): poses near the answer (the
    poses the commands came from) to start a head of joint chains from; the closed-form class starts
    from its table."""
    m = model0.machine
    d = np.asarray(d, float)
    fk = nominal_fk(m, d, None if m.classic else guess)
    poses = np.where(fk.converged[:, None], fk.pose, 0.0)
    if fk.closure is not None and fk.converged.all():  # a head of joint chains: the closure is at hand
        from hkmu.head.inverse import ik_of_closure

        ik = ik_of_closure(m, poses, fk.closure)
    else:
        ik = inverse_kinematics(m, poses)
    J0 = model0.from_state(ik).J
    ok = fk.converged & ik.reachable
    return NominalState(poses=poses, R=ik.state.R, p=poses[:, 2:5], J0=J0, ok=ok,
                        exact=prepare_exact(model0, poses))


def actual_platform(model0: ErrorModel, state: NominalState, theta) -> tuple[np.ndarray, np.ndarray]:
    """Exact platform frames of the built machine with errors ``theta`` at the commands of ``state``.

    Parameters
    ----------
    model0 : ErrorModel
        Its closure decides how the overconstrained head settles.
    theta : ndarray (n,) or (N, n)
        Error vector(s), SI.

    Returns
    -------
    R : (N, 3, 3), p : (N, 3)
        Orientation and O' position relative to the actual worktable (worktable axes, m), from
        :func:`hkmu.model.exact.exact_pose`.
    """
    ep = exact_pose(model0, None, theta, prepared=state.exact)
    return ep.R, ep.p


# ---------------------------------------------------------------------------------------
# Measurement models (hkmu.calibration.measurement) over a campaign of several kinds, and their Jacobian
# ---------------------------------------------------------------------------------------


def _apply_frame(T, x) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


def _instrument_pose(T, R, p) -> tuple[np.ndarray, np.ndarray]:
    """The platform frame in instrument coordinates: ``R_T R`` and ``T p``."""
    return T[:3, :3] @ R, _apply_frame(T, p)


def _by_kind(campaign: Campaign):
    """``(kind, rows, offset, pivot)`` for each kind present."""
    for kind in KINDS:
        rows = np.flatnonzero(campaign.kind == kind)
        if rows.size:
            yield kind, rows, campaign.offset[rows], campaign.pivot[rows]


def predict(campaign: Campaign, R, p, spindle_axis, T=None) -> np.ndarray:
    """Predicted measurements of every row from the platform frames (worktable), (N, 6) padded.

    Point and pose rows are read in the instrument frame ``T`` (instrument <- worktable, default
    identity); distances do not depend on it (their pivots are on the table).  The models are
    :func:`hkmu.calibration.measurement.predict`.
    """
    T = np.eye(4) if T is None else T
    Ri, pi = _instrument_pose(T, R, p)
    out = np.full((campaign.n_rows, SLOTS), np.nan)
    for kind, rows, offset, pivot in _by_kind(campaign):
        if kind == "distance":
            out[rows, :1] = measurement.predict(kind, R[rows], p[rows], spindle_axis, offset, pivot)
        else:
            out[rows, :N_EQUATIONS[kind]] = measurement.predict(kind, Ri[rows], pi[rows], spindle_axis, offset)
    return out


def weighted_residuals(campaign: Campaign, predicted) -> np.ndarray:
    """``(measured - predicted) / sigma`` of every equation, in campaign order, (m,)."""
    return ((campaign.values - predicted) / campaign.slot_sigma)[campaign.mask]


def measurement_jacobian(campaign: Campaign, state: NominalState, spindle_axis, T=None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of the predicted measurements with respect to the errors and the frame.

    :func:`hkmu.calibration.measurement.model_jacobian` gives each reading's derivative by a small twist of
    the platform ``(omega, v)`` at O'; the error map ``J0`` at O' gives that twist per unit error
    (worktable axes, turned into instrument axes by ``R_T``).  A frame perturbation
    ``(omega_f, v_f)`` (``T <- Exp(omega_f) T`` then ``+ v_f``) moves the platform, seen from the
    instrument, by the twist ``(omega_f, v_f + omega_f x p_i)`` at O'.

    Returns
    -------
    H : ndarray (m, n)
        Per unit error (SI), equations in campaign order.
    F : ndarray (m, 6)
        Per unit frame twist ``(omega_f, v_f)`` (rad, m); zero for distance rows.
    """
    T = np.eye(4) if T is None else T
    RT = T[:3, :3]
    Ri, pi = _instrument_pose(T, state.R, state.p)
    J0 = state.J0
    N, n = J0.shape[0], J0.shape[-1]
    J0_instr = np.concatenate([RT @ J0[:, :3], RT @ J0[:, 3:]], axis=1)
    frame_twist = np.zeros((N, 6, 6))
    frame_twist[:, :3, :3] = frame_twist[:, 3:, 3:] = np.eye(3)
    frame_twist[:, 3:, :3] = -skew(pi)
    H = np.zeros((N, SLOTS, n))
    F = np.zeros((N, SLOTS, 6))
    for kind, rows, offset, pivot in _by_kind(campaign):
        k = N_EQUATIONS[kind]
        if kind == "distance":
            MJ = measurement.model_jacobian(kind, state.R[rows], state.p[rows], spindle_axis, offset, pivot)
            H[rows, :k] = MJ @ J0[rows]
        else:
            MJ = measurement.model_jacobian(kind, Ri[rows], pi[rows], spindle_axis, offset)
            H[rows, :k] = MJ @ J0_instr[rows]
            F[rows, :k] = MJ @ frame_twist[rows]
    mask = campaign.mask
    return H[mask], F[mask]


def register_points(table_points, instrument_points) -> np.ndarray:
    """Rigid transform (4, 4) instrument <- worktable that best maps one point set on the other
    (Kabsch: least squares over rotations and translations).

    Raises
    ------
    ValueError
        With fewer than 3 points or collinear points (the rotation is not determined).
    """
    a = np.asarray(table_points, float)
    b = np.asarray(instrument_points, float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    Hm = (a - ca).T @ (b - cb)
    U, sv, Vt = np.linalg.svd(Hm)
    if a.shape[0] < 3 or sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise ValueError("the frame needs at least 3 non-collinear measured points")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def frame_from_twist(xi, T0) -> np.ndarray:
    """``exp(xi) T0`` for a frame twist ``xi = (omega_f, v_f)`` in instrument axes, (4, 4).

    The rotation turns about the instrument origin, then ``v_f`` translates: a point ``y`` of
    the instrument frame goes to ``Exp(omega_f) y + v_f`` (to first order ``y + omega_f x y + v_f``,
    the derivative :func:`measurement_jacobian` uses).
    """
    T = np.eye(4)
    Rf = so3_exp(np.asarray(xi[:3], float))
    T[:3, :3] = Rf @ T0[:3, :3]
    T[:3, 3] = Rf @ T0[:3, 3] + np.asarray(xi[3:], float)
    return T


@dataclass(frozen=True, eq=False)
class Layout:
    """Where the parameters of a fit sit: free machine errors, then the frame twist (if any)."""

    free: np.ndarray  # (k,) machine-error columns estimated
    n_errors: int
    frame: bool
    frame_scale: np.ndarray = field(default_factory=lambda: np.ones(6))

    @property
    def size(self) -> int:
        return len(self.free) + (6 if self.frame else 0)

    def split(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Scaled machine errors (n,) with zeros where not free, and the frame twist (6,)."""
        u = np.zeros(self.n_errors)
        u[self.free] = x[:len(self.free)]
        xi = x[len(self.free):] * self.frame_scale if self.frame else np.zeros(6)
        return u, xi


# ---------------------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------------------


def robust_loss(kind: str, n_measured: int, scale: float = ROBUST_SCALE):
    """A ``least_squares`` loss that is robust on the first ``n_measured`` residuals only.

    The prior rows (the scaled errors themselves) keep the plain quadratic loss: a robust loss
    there would let large errors escape their prior.  ``rho_C(z) = C^2 rho(z / C^2)`` with
    ``C = scale`` (in sigmas); returns the callable least_squares expects (rho, rho', rho'').
    """
    if kind == "linear":
        return "linear"
    if kind not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}, got {kind!r}")
    C2 = scale**2

    def loss(z):
        out = np.empty((3, z.size))
        zm = z[:n_measured] / C2
        if kind == "soft_l1":
            t = 1.0 + zm
            rho, d1, d2 = 2.0 * (np.sqrt(t) - 1.0), t**-0.5, -0.5 * t**-1.5
        else:  # huber
            inner = zm <= 1.0
            safe = np.where(inner, 1.0, zm)
            rho = np.where(inner, zm, 2.0 * np.sqrt(safe) - 1.0)
            d1 = np.where(inner, 1.0, safe**-0.5)
            d2 = np.where(inner, 0.0, -0.5 * safe**-1.5)
        out[0, :n_measured], out[1, :n_measured], out[2, :n_measured] = C2 * rho, d1, d2 / C2
        out[0, n_measured:], out[1, n_measured:], out[2, n_measured:] = z[n_measured:], 1.0, 0.0
        return out

    return loss


@dataclass(frozen=True, eq=False)
class Problem:
    """Everything a fit needs that does not change while it runs."""

    model0: ErrorModel
    state: NominalState
    campaign: Campaign
    layout: Layout
    T0: np.ndarray
    prior: bool
    A: np.ndarray  # (m, n) scaled machine Jacobian
    Af: np.ndarray  # (m, 6) scaled frame Jacobian (columns times layout.frame_scale)

    @property
    def sigma0(self) -> np.ndarray:
        return self.model0.sigmas

    def frames(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Error vector (SI, n) and frame (4, 4) of parameters ``x``."""
        u, xi = self.layout.split(x)
        return self.sigma0 * u, frame_from_twist(xi, self.T0)

    def residuals(self, x) -> np.ndarray:
        """Weighted residuals ``(predicted - measured) / sigma`` (m,), the prior rows after them."""
        theta, T = self.frames(x)
        R, p = actual_platform(self.model0, self.state, theta)
        r = -weighted_residuals(self.campaign, predict(self.campaign, R, p, self.model0.machine.spindle_axis, T))
        if self.prior:
            r = np.concatenate([r, x[:len(self.layout.free)]])
        return r

    def jacobian(self, x=None) -> np.ndarray:
        """Constant Jacobian of :meth:`residuals` (the linear map at the nominal poses)."""
        J = np.concatenate([self.A[:, self.layout.free]] + ([self.Af] if self.layout.frame else []), axis=1)
        if self.prior:
            k = len(self.layout.free)
            J = np.concatenate([J, np.eye(k, J.shape[1])], axis=0)
        return J


def build_problem(model0: ErrorModel, campaign: Campaign, *, frame: bool, prior: bool, free=None,
                  state: NominalState | None = None) -> Problem:
    """The fit of ``campaign`` with the machine errors ``free`` (default all) and optionally the frame."""
    state = nominal_state(model0, campaign.d) if state is None else state
    spindle = model0.machine.spindle_axis
    T0 = np.eye(4)
    if frame:
        R, p = state.R, state.p
        pred = predict(campaign, R, p, spindle)
        pos = np.isin(campaign.kind, ("point", "pose"))
        T0 = register_points(_points_of(campaign, pred)[pos], campaign.values[pos, :3])
    H, F = measurement_jacobian(campaign, state, spindle, T0)
    w = 1.0 / campaign.slot_sigma[campaign.mask]
    A = H * w[:, None] * model0.sigmas
    Af = F * w[:, None]
    scale = 1.0 / np.where(np.linalg.norm(Af, axis=0) > 0, np.linalg.norm(Af, axis=0), 1.0)
    n = len(model0.errors)
    layout = Layout(free=np.arange(n) if free is None else np.asarray(free, int), n_errors=n, frame=frame,
                    frame_scale=scale)
    return Problem(model0=model0, state=state, campaign=campaign, layout=layout, T0=T0, prior=prior, A=A,
                   Af=Af * scale)


def _points_of(campaign: Campaign, predicted) -> np.ndarray:
    """Predicted worktable positions of the point-like rows (targets, or O' of pose rows), (N, 3)."""
    return predicted[:, :3]


def fit(problem: Problem, loss: str = "linear", max_nfev: int = 60):
    """Minimise the (robust) sum of squares of :meth:`Problem.residuals` (``least_squares``, trf).

    Returns the ``scipy.optimize.OptimizeResult``; ``x`` holds the scaled free errors then the
    scaled frame twist.
    """
    from scipy.optimize import least_squares

    x0 = np.zeros(problem.layout.size)
    n_meas = problem.campaign.n_equations
    J = problem.jacobian()
    return least_squares(problem.residuals, x0, jac=lambda x: J, method="trf",
                         loss=robust_loss(loss, n_meas), f_scale=1.0, x_scale=1.0,
                         ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)


# ---------------------------------------------------------------------------------------
# Predicted accuracy after calibration and correction
# ---------------------------------------------------------------------------------------


def study_poses(machine, n: int = 21) -> np.ndarray:
    """Reachable poses of both study grids (orientation and position workspaces), (P, 5)."""
    from hkmu.statistics.accuracy import study_grid

    grids = [study_grid(machine, ws, n) for ws in ("orientation", "position")]
    return np.concatenate([g.poses[g.reachable] for g in grids])


def prediction_weights(model: ErrorModel, poses) -> tuple[np.ndarray, np.ndarray]:
    """Mean squared tool-point and tool-axis error per scaled error pair over ``poses``.

    With the estimation error ``e = u_hat - u`` (scaled units) of covariance ``E``, the mean
    squared tool-point error over the poses after correcting with the estimate is
    ``tr(G_point E)`` (m^2) and the tool-axis one ``tr(G_axis E)`` (rad^2, the rotation about the
    spindle axis left out: it does not change the cut).

    Returns
    -------
    G_point, G_axis : ndarray (n, n)
    """
    emap = model(poses)
    J = emap.J * model.sigmas  # (P, 6, n) per scaled error
    Jx = J[:, 3:, :]
    axis = emap_axis(model, poses)  # (P, 3) unit tool axis, worktable axes
    perp = np.eye(3) - axis[:, :, None] * axis[:, None, :]
    Jw = perp @ J[:, :3, :]
    P = J.shape[0]
    return (np.einsum("pin,pim->nm", Jx, Jx) / P, np.einsum("pin,pim->nm", Jw, Jw) / P)


def emap_axis(model: ErrorModel, poses) -> np.ndarray:
    """Nominal tool axis (R @ spindle_axis) at ``poses``, (P, 3)."""
    ik = inverse_kinematics(model.machine, poses, check=False)
    return ik.state.R @ model.machine.spindle_axis


def estimation_error_covariance(A, prior: bool, free, noise_factor: float = 1.0) -> np.ndarray:
    """Covariance of ``u_hat - u`` over machines drawn from the prior (scaled units), (n, n).

    MAP: the posterior ``(A^T A / s^2 + I)^-1``.  Base parameters only: the estimate is
    ``u_hat = E_B A_B^+ (A u + e)`` (zeros outside the base), so ``u_hat - u = (K - I) u +
    E_B A_B^+ e`` with ``K = E_B A_B^+ A``: its covariance ``(K - I)(K - I)^T + s^2 E_B (A_B^T
    A_B)^-1 E_B^T`` counts the errors outside the base at their prior spread.
    """
    from hkmu.calibration.identifiability import posterior_covariance

    if prior:
        return posterior_covariance(A, True, noise_factor)
    n = A.shape[1]
    free = np.asarray(free, int)
    K = np.zeros((n, n))
    if free.size:
        K[free] = np.linalg.pinv(A[:, free]) @ A
    D = K - np.eye(n)
    return D @ D.T + posterior_covariance(A, False, noise_factor, free)


# ---------------------------------------------------------------------------------------
# Calibration of one machine
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Calibration:
    """The result of :func:`calibrate` (SI units; see :meth:`to_dict` for the JSON form).

    Attributes
    ----------
    names : list of str
    theta, std : ndarray (n,)
        Identified errors and their standard deviations (the prior sigma for errors left at 0
        without a prior).
    identifiability : Identifiability
        Of the machine errors once the frame (if estimated) has taken its share.
    frame : ndarray (4, 4)
        Instrument <- worktable (identity for a registered instrument).
    """

    names: list
    theta: np.ndarray
    std: np.ndarray
    identifiability: Identifiability
    frame: np.ndarray
    frame_estimated: bool
    absorbed_by_frame: list
    correlations: list
    residual_rms: dict
    outliers: list
    iterations: int
    converged: bool
    noise_factor: float | None
    dof: float
    predicted_rms_m: float
    predicted_axis_rms_rad: float
    holdout_rms: dict | None
    closure: str
    prior: str
    loss: str
    n_rows: int
    n_equations: int

    def to_dict(self) -> dict:
        """The JSON document of ``hkmu calibrate`` (its documented keys)."""
        ident = self.identifiability
        names = self.names
        status = ident.status
        return {
            "identified": {nm: {"value": float(self.theta[k]), "std": float(self.std[k]),
                                "identifiable": bool(status[k] == "alone"), "status": str(status[k])}
                           for k, nm in enumerate(names)},
            "rank": int(ident.rank), "n_parameters": int(ident.n_parameters),
            "base_groups": [{"base": names[g["base"]], "members": {names[k]: c for k, c in g["members"].items()}}
                            for g in ident.groups],
            "condition_number": float(ident.condition_number),
            "observability": {"O1": float(ident.O1), "O4": float(ident.O4)},
            "correlations": self.correlations,
            "residual_rms_m": {when: {k: v["m"] for k, v in self.residual_rms[when].items()}
                               for when in ("before", "after")},
            "residual_rms_rad": {when: {k: v["rad"] for k, v in self.residual_rms[when].items() if "rad" in v}
                                 for when in ("before", "after")},
            "iterations": int(self.iterations), "converged": bool(self.converged),
            "outliers": self.outliers,
            "frame": {"estimated": self.frame_estimated,
                      "rotation_vector_rad": so3_log(self.frame[:3, :3]).tolist(),
                      "translation_m": self.frame[:3, 3].tolist(), "absorbs": self.absorbed_by_frame},
            "predicted_rms_m": self.predicted_rms_m, "predicted_axis_rms_rad": self.predicted_axis_rms_rad,
            "holdout_rms_m": None if self.holdout_rms is None else {k: v["m"] for k, v in self.holdout_rms.items()},
            "noise_factor": self.noise_factor, "degrees_of_freedom": self.dof,
            "closure": self.closure, "prior": self.prior, "loss": self.loss,
            "n_rows": self.n_rows, "n_equations": self.n_equations,
        }


def kind_rms(campaign: Campaign, weighted) -> dict[str, dict[str, float]]:
    """RMS over rows of each kind of the residual vector length, from weighted residuals (m,).

    ``{"point": {"m": ...}, "pose": {"m": ..., "rad": ...}, "distance": {"m": ...}}`` for the kinds
    present: the length of a row's position residual (m) and of its rotation residual (rad).
    """
    slots = np.zeros((campaign.n_rows, SLOTS))
    slots[campaign.mask] = weighted * campaign.slot_sigma[campaign.mask]
    out = {}
    for kind in KINDS:
        rows = campaign.kind == kind
        if not rows.any():
            continue
        pos = np.sqrt(np.mean(np.sum(slots[rows, :3] ** 2, axis=-1)))
        out[kind] = {"m": float(pos)}
        if kind == "pose":
            out[kind]["rad"] = float(np.sqrt(np.mean(np.sum(slots[rows, 3:] ** 2, axis=-1))))
    return out


def split_holdout(n_rows: int, fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rows to fit and rows held out (a seeded random share ``fraction`` of them), ascending."""
    k = int(round(fraction * n_rows))
    order = np.random.default_rng(seed).permutation(n_rows)
    return np.sort(order[k:]), np.sort(order[:k])


def _without_frame(A, Af) -> np.ndarray:
    """The machine columns with their component in the span of the frame columns removed."""
    if Af.shape[1] == 0 or not np.any(Af):
        return A
    Q, s, _ = np.linalg.svd(Af, full_matrices=False)
    Q = Q[:, s > 1e-12 * s[0]]
    return A - Q @ (Q.T @ A)


class ImplausibleMeasurements(ValueError):
    """The linearised fit of the measurements needs an error far beyond its tolerance: the data
    describe another machine, unit or frame.  Raised by :func:`calibrate` before the nonlinear fit."""

    def __init__(self, name: str, multiple: float, residual_rms: dict):
        super().__init__(f"the linearised fit needs {name} at {multiple:.3g} times its tolerance")
        self.name, self.multiple, self.residual_rms = name, multiple, residual_rms


def calibrate(machine, campaign: Campaign, *, closure: str = "paper", frame: str = "table",
              prior: str = "tolerances", loss: str = "linear", holdout: float = 0.0, seed: int = 0,
              grid: int = 21, refuse_beyond: float | None = None) -> Calibration:
    """Identify the errors of one machine from a measurement campaign (module docstring).

    Parameters
    ----------
    machine : Machine
    campaign : Campaign
    closure : {"paper", "lstsq"}
        Overconstraint model of the exact model fitted (and of its linear map).
    frame : {"table", "unknown"}
    prior : {"tolerances", "none"}
    loss : {"linear", "soft_l1", "huber"}
    holdout : float
        Share of rows kept out of the fit to check its predictions (0 for none).
    grid : int
        Points per axis of the study grids over which ``predicted_rms_m`` is averaged.
    refuse_beyond : float, optional
        With the linear loss: raise :class:`ImplausibleMeasurements` at once, without the
        nonlinear fit, when the linearised fit (one Gauss-Newton step from zero errors) needs an
        error beyond this multiple of its tolerance (data in mm read as m need about 1e6).
    """
    with single_threaded_blas():  # small dense matrices: one BLAS thread is fastest, and never oversubscribes
        return _calibrate(machine, campaign, closure, frame, prior, loss, holdout, seed, grid, refuse_beyond)


def _refuse_implausible(problem: Problem, r0: np.ndarray, limit: float) -> None:
    """:class:`ImplausibleMeasurements` if the linearised estimate from residuals ``r0`` at zero
    errors needs an error beyond ``limit`` times its tolerance."""
    x = -np.linalg.lstsq(problem.jacobian(), r0, rcond=None)[0]
    theta, _ = problem.frames(x)
    tol = problem.model0.tolerances
    ratio = np.abs(theta) / np.where(tol > 0, tol, np.inf)
    k = int(np.argmax(ratio))
    if ratio[k] > limit:
        m = problem.campaign.n_equations
        raise ImplausibleMeasurements(problem.model0.errors[k].name, float(ratio[k]),
                                      kind_rms(problem.campaign, r0[:m]))


def _calibrate(machine, campaign, closure, frame, prior, loss, holdout, seed, grid, refuse_beyond) -> Calibration:
    model0 = ErrorModel(machine, closure, tool_offset=0.0)
    fit_rows, held = split_holdout(campaign.n_rows, holdout, seed) if holdout else (np.arange(campaign.n_rows), None)
    train = campaign.subset(fit_rows)
    base = build_problem(model0, train, frame=frame == "unknown", prior=True)
    A_perp = _without_frame(base.A, base.Af) if base.layout.frame else base.A
    ident = _named_identifiability(A_perp, model0.sigmas)
    use_prior = prior == "tolerances"
    free = np.arange(len(model0.errors)) if use_prior else ident.base
    layout = Layout(free=free, n_errors=base.layout.n_errors, frame=base.layout.frame,
                    frame_scale=base.layout.frame_scale)
    problem = Problem(model0=model0, state=base.state, campaign=train, layout=layout, T0=base.T0,
                      prior=use_prior, A=base.A, Af=base.Af)
    r0 = problem.residuals(np.zeros(layout.size))
    before = r0[:train.n_equations]
    if refuse_beyond is not None and loss == "linear":  # a robust loss may still discount gross outliers
        _refuse_implausible(problem, r0, refuse_beyond)
    res = fit(problem, loss)
    theta, T = problem.frames(res.x)
    r = res.fun[:train.n_equations]
    return _assemble(machine, model0, problem, ident, A_perp, res, theta, T, before, r,
                     campaign.subset(held) if held is not None else None, closure, prior, loss, grid)


ABSORBED_SHARE = 0.99
"""A machine error whose effect on the measurements lies this much in the span of the frame's
is absorbed by the frame (the two cannot be told apart)."""
CHI2_1_MEDIAN = 0.454936423119572
"""Median of the chi-square law with one degree of freedom (robust noise estimate)."""


def _named_identifiability(A_perp, sigma0):
    from hkmu.calibration.identifiability import identifiability

    return identifiability(A_perp, prior_sigma=sigma0)


def _absorbed(A, Af, names) -> list[str]:
    """Errors whose scaled columns lie (to ABSORBED_SHARE) in the span of the frame columns."""
    if not np.any(Af):
        return []
    norm = np.linalg.norm(A, axis=0)
    left = np.linalg.norm(_without_frame(A, Af), axis=0)
    share = np.where(norm > 0, 1.0 - left / np.where(norm > 0, norm, 1.0), 0.0)
    return [names[k] for k in np.flatnonzero((norm > 1e-12 * norm.max()) & (share >= ABSORBED_SHARE))]


def _holdout_rms(model0, held: Campaign, theta, T) -> dict:
    state = nominal_state(model0, held.d)
    R, p = actual_platform(model0, state, theta)
    return kind_rms(held, weighted_residuals(held, predict(held, R, p, model0.machine.spindle_axis, T)))


def _assemble(machine, model0, problem: Problem, ident, A_perp, res, theta, T, before, r, held, closure, prior,
              loss, grid) -> Calibration:
    from hkmu.calibration.identifiability import (
        effective_parameters,
        outlier_rows,
        posterior_covariance,
        residual_variance,
        strong_correlations,
    )

    camp, layout = problem.campaign, problem.layout
    rows = camp.equation_row
    noise_for_outliers = max(float(np.median(r**2)) / CHI2_1_MEDIAN, 1.0) if r.size else 1.0
    out_rows = outlier_rows(r, rows, noise_for_outliers)
    inl = ~np.isin(rows, out_rows)
    A_in = A_perp[inl]
    p_eff = effective_parameters(A_in, problem.prior, layout.free) + (6 if layout.frame else 0)
    s2, dof = residual_variance(r[inl], int(inl.sum()), p_eff)
    nf = 1.0 if s2 is None else s2
    sig = model0.sigmas
    P = posterior_covariance(A_in, problem.prior, nf, layout.free)
    std = sig * np.sqrt(np.clip(np.diag(P), 0.0, None))
    if not problem.prior:
        fixed = np.ones(len(sig), bool)
        fixed[layout.free] = False
        std[fixed] = sig[fixed]
    E = estimation_error_covariance(A_in, problem.prior, layout.free, nf)
    Gp, Ga = prediction_weights(ErrorModel(machine, closure), study_poses(machine, grid))
    names = model0.names
    labels = camp.label or tuple(f"row {k + 1}" for k in range(camp.n_rows))
    return Calibration(
        names=names, theta=theta, std=std, identifiability=ident, frame=T, frame_estimated=layout.frame,
        absorbed_by_frame=_absorbed(problem.A, problem.Af, names) if layout.frame else [],
        correlations=strong_correlations(P, names), outliers=[labels[k] for k in out_rows],
        residual_rms={"before": kind_rms(camp, before), "after": kind_rms(camp, r)},
        iterations=int(res.nfev), converged=bool(res.status > 0), noise_factor=s2, dof=dof,
        predicted_rms_m=float(np.sqrt(max(np.trace(Gp @ E), 0.0))),
        predicted_axis_rms_rad=float(np.sqrt(max(np.trace(Ga @ E), 0.0))),
        holdout_rms=None if held is None else _holdout_rms(model0, held, theta, T),
        closure=closure, prior=prior, loss=loss, n_rows=camp.n_rows, n_equations=camp.n_equations)
