"""The tool's error after compensation or calibration: the error maps (:class:`ToolErrorMap`,
:class:`CalibrationErrorMap`) of the study grids and how they are built."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hkmu.core.choices import AFTER, COMPENSATION_METHODS
from hkmu.core.exceptions import UsageError
from hkmu.design.tolerancing._common import INDICES, WORKSPACES
from hkmu.statistics.accuracy import monte_carlo, study_grid


@dataclass(frozen=True, eq=False)
class ToolErrorMap:
    """The tool's error twist as a function of the error variances, at the poses of both study grids.

    The covariance is ``C(v) = sum_k v_k G_k G_k^T``: for the linear cases (nothing removed,
    compensation) ``G = M`` does not depend on ``v``.  A calibration map (posterior
    covariance, see :func:`tool_error_map`) overrides :meth:`covariance` and :meth:`columns`.

    Attributes
    ----------
    after : str            ``none``, ``compensation`` or ``calibration``.
    method : str or None   the compensation method.
    M : ndarray (P, 6, n)  rows (omega, v) at the tool point per unit error.
    workspace : ndarray (P,) of int   0 orientation grid, 1 position grid.
    poses : ndarray (P, 5)  (psi, theta, x0, y0, z0), rad and m.
    grids : tuple of :class:`~hkmu.statistics.accuracy.Grid`   the two grids (for maps of the results).
    """

    after: str
    method: str | None
    M: np.ndarray
    workspace: np.ndarray
    poses: np.ndarray
    grids: tuple

    homogeneous = True
    """Whether every statistic is 1-homogeneous in the tolerances (a map linear in the variances)."""
    sampled_as_is = True
    """Whether :meth:`monte_carlo` samples ``M`` itself with the sigmas (the check may then drop poses
    block by block, :func:`hkmu.statistics.largest.largest_estimate`)."""

    @property
    def n_poses(self) -> int:
        return self.M.shape[0]

    def covariance(self, v, rows=None) -> np.ndarray:
        """``C`` (P, 6, 6) for variances ``v`` (n,), SI; ``rows`` selects poses."""
        M = self.M if rows is None else self.M[rows]
        return (M * np.asarray(v, float)) @ np.swapaxes(M, -1, -2)

    def columns(self, v, rows=None) -> np.ndarray:
        """``G`` (P, 6, n) with ``dC/dv_k = G_k G_k^T``."""
        return self.M if rows is None else self.M[rows]

    def scope_masks(self) -> dict[str, np.ndarray]:
        """Boolean masks (P,) of the poses of each scope (orientation, position, both)."""
        return {"orientation": self.workspace == 0, "position": self.workspace == 1,
                "both": np.ones(self.n_poses, bool)}

    def monte_carlo(self, sigmas, samples: int, seed: int = 0, progress=None, rows=None, indices=INDICES) -> dict:
        """Monte Carlo statistics (:func:`hkmu.statistics.accuracy.monte_carlo`) of the linear map over built machines.

        Workspace by workspace, on the same machines: a pose's statistics do not depend on the
        other poses (bit for bit), and the maps are those of the accuracy study's grids, whose
        results :func:`hkmu.statistics.accuracy.monte_carlo` keeps (the shipped tolerances are not sampled
        twice).  ``rows`` (indices): only those poses, NaN at the others.  ``indices``: only those
        of ``sigma_T``, ``sigma_R`` (only their rows of the maps multiplied; the same floats).
        """
        return self._per_workspace(lambda M, sub: monte_carlo(M, sigmas, samples, seed, progress=sub, indices=indices),
                                   self.M, progress, rows, indices)

    def _per_workspace(self, run, M, progress, rows, indices=INDICES) -> dict:
        """``run(M[part], progress)`` for each workspace's part of ``rows`` (default all), gathered into (P,)
        arrays of each of ``indices``."""
        selected = np.arange(self.n_poses) if rows is None else np.asarray(rows, dtype=int)
        parts = [selected[self.workspace[selected] == k] for k in range(len(WORKSPACES))]
        parts = [part for part in parts if part.size]
        results = [run(M[part], None if progress is None else _progress_share(progress, parts, k))
                   for k, part in enumerate(parts)]
        out: dict = {name: {} for name in indices}
        for name in indices:
            for key in (results[0][name] if results else ()):
                vals = np.full(self.n_poses, np.nan)
                for part, res in zip(parts, results, strict=True):
                    vals[part] = res[name][key]
                out[name][key] = vals
        return out


def _progress_share(progress, parts: list, k: int):
    """``progress(done, total)`` of part ``k`` of ``parts`` (index arrays), reported on the whole."""
    before, total = sum(len(p) for p in parts[:k]), sum(len(p) for p in parts)
    return lambda done, _n: progress(before + done, total)


def _ident(model):
    from hkmu.statistics.identification import modified_projection_method, projection_method

    proj = projection_method(model)
    return {"projection": proj, "modified": modified_projection_method(model, projection=proj)}


def _study_poses(model, n: int):
    grids = tuple(study_grid(model.machine, ws, n) for ws in WORKSPACES)
    poses = np.concatenate([g.poses[g.reachable] for g in grids])
    workspace = np.concatenate([np.full(int(g.reachable.sum()), k) for k, g in enumerate(grids)])
    if len(poses) == 0:
        raise UsageError(model.machine.source, "study grids", "no pose of either study grid is reachable")
    return grids, poses, workspace


def tool_error_map(model, after: str = "none", method: str | None = None, n: int = 21, ident=None) -> ToolErrorMap:
    """The tool's error map at the reachable poses of both study grids (unreachable poses are left out).

    Parameters
    ----------
    model : ErrorModel
    after : {"none", "compensation", "calibration"}
        ``none``: ``G = J``; ``compensation``: the residual map of ``method``'s compensated set
        (actuator zero offsets counted as calibrated, as in ``hkmu compensate``);
        ``calibration``: the error left after calibrating with a planned campaign and correcting
        with the estimate (:func:`calibration_map`).
    method : {"projection", "modified", "machine"}
        Compensation method (default ``modified``).
    n : int
        Grid points per axis (the paper's 21).
    ident : dict, optional
        ``{"projection": ..., "modified": ...}`` identification results (computed if omitted).

    Raises
    ------
    UsageError
        For unknown names.
    """
    from hkmu.statistics.compensation import compensated_sets

    if after not in AFTER:
        raise UsageError("--after", f"must be one of {', '.join(AFTER)}, got {after!r}")
    if after == "calibration":
        return calibration_map(model, n)
    if after == "none":
        return compensation_maps(model, {}, n)["none"]
    method = method or "modified"
    if method not in COMPENSATION_METHODS:
        raise UsageError("--method", f"must be one of {', '.join(COMPENSATION_METHODS)}, got {method!r}")
    return compensation_maps(model, {method: compensated_sets(model, ident or _ident(model))[method]}, n)[method]


CALIBRATION_CAMPAIGN = {"n_commands": 40, "kind": "point", "offsets": (0.0, 0.1), "noise_m": 5e-6}
"""The campaign of ``--after calibration``: the main case of the calibration study."""


@dataclass(frozen=True, eq=False)
class CalibrationErrorMap(ToolErrorMap):
    r"""The tool's error after calibration and correction, as a function of the error variances.

    A machine calibrated from a campaign with information ``F = A^T A`` (``A`` the measurement
    Jacobian over the noise, SI) and the tolerance prior ``V = diag(v)`` has the estimation error
    covariance ``P(v) = (F + V^-1)^-1 = S (S F S + I)^-1 S`` (``S = V^(1/2)``); correcting with the
    estimate leaves the tool with ``M (theta - theta_hat)``, so

    .. math:: C(v) = M P(v) M^T, \qquad \frac{\partial C}{\partial v_k} = G_k G_k^T,\quad
              G_k = M P e_k / v_k

    (from ``dP/dv_k = P V^-1 e_k e_k^T V^-1 P``).  ``M`` is the error map at the tool point with
    the rotation about the spindle axis left out of its angular rows (the correction does not
    control it and it does not change the cut).  ``C`` is not linear in ``v``: the allocation
    solves it with SLSQP (a local optimum, then checked with the exact statistics and Monte
    Carlo), not with the linearisation that is exact for the linear maps.
    """

    F: np.ndarray | None = None  # (n, n) information of the campaign, SI (always given)
    homogeneous = False  # the measurement noise sets a floor that no tolerance changes
    sampled_as_is = False  # the maps sampled are M L, workspace by workspace

    def _factors(self, v):
        assert self.F is not None
        s = np.sqrt(np.clip(np.asarray(v, float), 1e-300, None))
        K = np.linalg.inv(s[:, None] * self.F * s[None, :] + np.eye(len(s)))
        return s, K

    def posterior(self, v) -> np.ndarray:
        """``P(v)`` (n, n), SI."""
        s, K = self._factors(v)
        return s[:, None] * K * s[None, :]

    def covariance(self, v, rows=None) -> np.ndarray:
        M = self.M if rows is None else self.M[rows]
        return M @ self.posterior(v) @ np.swapaxes(M, -1, -2)

    def columns(self, v, rows=None) -> np.ndarray:
        M = self.M if rows is None else self.M[rows]
        s, K = self._factors(v)
        return M @ (s[:, None] * K / s[None, :])  # M P diag(1/v) = M S K S^-1

    def monte_carlo(self, sigmas, samples: int, seed: int = 0, progress=None, rows=None, indices=INDICES) -> dict:
        """Monte Carlo over calibrated machines: estimation errors drawn from ``N(0, P)``; ``rows`` and
        ``indices`` as :meth:`ToolErrorMap.monte_carlo`."""
        P = self.posterior(np.asarray(sigmas, float) ** 2)
        w, U = np.linalg.eigh(P)
        L = U * np.sqrt(np.clip(w, 0.0, None))
        ones = np.ones(L.shape[1])
        return self._per_workspace(lambda M, sub: monte_carlo(M @ L, ones, samples, seed, progress=sub,
                                                              indices=indices), self.M, progress, rows, indices)


def calibration_map(model, n: int = 21, campaign: dict | None = None) -> CalibrationErrorMap:
    """The tool's error map after calibration (:class:`CalibrationErrorMap`) on both study grids.

    The campaign (default :data:`CALIBRATION_CAMPAIGN`) is planned once, D-optimal under the
    machine's own tolerances (:func:`hkmu.calibration.planning.plan_campaign`); changing the tolerances then
    changes the prior of the fit, not the commands.
    """
    from hkmu.calibration.planning import candidate_blocks, plan_campaign
    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.model.errors import ErrorModel

    c = {**CALIBRATION_CAMPAIGN, **(campaign or {})}
    machine = model.machine
    planned = plan_campaign(machine, c["n_commands"], c["kind"], c["offsets"], closure=model.closure,
                            noise_m=c["noise_m"])
    model0 = ErrorModel(machine, model.closure, tool_offset=0.0)
    blocks, _ = candidate_blocks(model0, planned.poses, c["kind"], c["offsets"], noise_m=c["noise_m"])
    A = blocks.reshape(-1, blocks.shape[-1]) / model0.sigmas  # over the noise, per SI error
    grids, poses, workspace = _study_poses(model, n)
    ik = inverse_kinematics(machine, poses, check=False)
    M = model.from_state(ik).J.copy()
    axis = ik.state.R @ machine.spindle_axis
    M[:, :3] -= axis[:, :, None] * np.einsum("pi,pin->pn", axis, M[:, :3])[:, None, :]
    return CalibrationErrorMap("calibration", None, M, workspace, poses, grids, F=A.T @ A)


def compensation_maps(model, sets: dict, n: int = 21) -> dict[str, ToolErrorMap]:
    """``{"none": J, name: residual map of compensating the set}`` on both study grids.

    ``sets`` maps names to boolean masks (n,) of the compensated errors
    (:func:`hkmu.statistics.compensation.residual_maps`; ``machine`` also frees the spindle roll).
    """
    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.statistics.compensation import residual_maps

    grids, poses, workspace = _study_poses(model, n)
    ik = inverse_kinematics(model.machine, poses, check=False)
    out = {"none": ToolErrorMap("none", None, model.from_state(ik).J, workspace, poses, grids)}
    if sets:
        maps = residual_maps(model, ik, sets)
        out.update({name: ToolErrorMap("compensation", name, maps.R[name], workspace, poses, grids) for name in sets})
    return out
