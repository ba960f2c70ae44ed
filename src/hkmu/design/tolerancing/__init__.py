r"""Tolerance design: sensitivities, least-cost allocation for an accuracy spec, the paper's numbers.

The paper sorts the source errors into compensable and noncompensable ones and stops
there; this package says *which* tolerances to choose.

The model
---------
A tolerance ``t_k`` (full width, SI) gives the error ``delta_k ~ N(0, sigma_k^2)``,
``sigma_k = t_k * sigma_fraction`` (1/6), independently.  At a pose the tool's error twist
left over *after* compensation or calibration is Gaussian with covariance

.. math:: C(v) = \sum_k v_k\, G_k G_k^T,\qquad v_k = \sigma_k^2,

where ``G`` is the error map ``J`` (nothing removed) or the residual map ``R`` of a
compensation method (:func:`hkmu.statistics.compensation.residual_maps`).  So ``E sigma_T^2 = tr C_T`` is
linear in ``v``, and every statistic of the composite indices (Eq 25) comes from the
eigenvalues of the 3 x 3 blocks of ``C`` (:func:`hkmu.statistics.gaussian_norm.exact_norm_stats`).  After
calibration the covariance is ``M P(v) M^T`` with the posterior ``P(v)`` of a campaign, which
is not linear in ``v`` (:class:`CalibrationErrorMap`).

Sensitivities (:func:`sensitivities`) are exact derivatives of those statistics: a
perturbation of ``C`` moves its eigenvalues by ``d lambda_i = q_i^T dC q_i``, and the mean and
the percentile of ``exact_norm_stats`` are explicit (mean) or implicit (percentile) functions
of the eigenvalues on the same quadrature rule, so their derivatives follow in closed form
(:func:`norm_stat_gradient`).  All three statistics (mean, percentile, RMS) are
1-homogeneous in the tolerances, so the *elasticities* ``(t_k / S) dS/dt_k`` add up to 1:
they are each error's share of the statistic.

Allocation (:func:`allocate`) minimises ``sum_k c_k(t_k)`` subject to the statistic being at
most the spec at every pose of both study grids, within per-error bounds.  The costs
``a + b/t`` (reciprocal) and ``a exp(-b t)`` (exponential) are convex in ``t``.  The
per-pose mean ``E|x| = 2 sqrt(2/pi) mean_u |diag(u . G_k) sigma|`` is a mean of norms of
``sigma``, hence convex in the tolerances; the RMS is a norm; the 99.73th percentile is
1-homogeneous and convex on every segment we have sampled (the tests check random
segments).  The problem is therefore solved in the tolerances themselves, on the stated
statistic, by SLSQP with analytic gradients over an active set of poses that grows until no
pose of the grids violates the spec; the result is checked by a KKT certificate
(:func:`kkt_check`) and by Monte Carlo (:func:`design_tolerances`).

Modules
-------
- :mod:`._common`: the indices, the percentile's key, the study grids, the relative tolerance on a spec.
- :mod:`.maps`: the tool's error after compensation or calibration (:class:`ToolErrorMap`,
  :class:`CalibrationErrorMap`, :func:`tool_error_map`, :func:`calibration_map`, :func:`compensation_maps`).
- :mod:`.indices`: statistics of the indices and their exact gradients (:func:`norm_stat_gradient`).
- :mod:`.sensitivity`: sensitivities and elasticities (:func:`sensitivities`).
- :mod:`.costs`: cost classes, costs and bounds, the ``--bounds`` TOML file (:func:`load_costs`; the
  table of the classes is in its docstring).
- :mod:`.allocation`: least-cost allocation (:func:`allocate`, :func:`kkt_check`, :func:`uniform_scale`).
- :mod:`.design`: a tolerance design: allocation, Monte Carlo check, comparison with uniform scaling
  (:func:`design_tolerances`).
- :mod:`.paper_fit`: what the paper's numbers imply (:func:`fit_paper`).
- :mod:`.report`: the report piece: sensitivity ranking, one allocation, the paper fit
  (:func:`tolerance_report`).

Each module imports only those above it in this list.
"""

from hkmu.core.choices import COST_MODELS as COST_MODELS
from hkmu.core.choices import GROUPINGS as GROUPINGS
from hkmu.core.choices import STATISTICS as STATISTICS
from hkmu.design.tolerancing._common import _STAT_KEY as _STAT_KEY
from hkmu.design.tolerancing._common import INDICES as INDICES
from hkmu.design.tolerancing._common import P_KEY as P_KEY
from hkmu.design.tolerancing._common import SCOPES as SCOPES
from hkmu.design.tolerancing._common import SPEC_RTOL as SPEC_RTOL
from hkmu.design.tolerancing._common import WORKSPACES as WORKSPACES
from hkmu.design.tolerancing.allocation import SOLVERS as SOLVERS
from hkmu.design.tolerancing.allocation import Allocation as Allocation
from hkmu.design.tolerancing.allocation import _all_values as _all_values
from hkmu.design.tolerancing.allocation import _Constraints as _Constraints
from hkmu.design.tolerancing.allocation import _initial_rows as _initial_rows
from hkmu.design.tolerancing.allocation import _interior_point as _interior_point
from hkmu.design.tolerancing.allocation import _pull_inside as _pull_inside
from hkmu.design.tolerancing.allocation import _start as _start
from hkmu.design.tolerancing.allocation import _working_set_interior_point as _working_set_interior_point
from hkmu.design.tolerancing.allocation import allocate as allocate
from hkmu.design.tolerancing.allocation import kkt_check as kkt_check
from hkmu.design.tolerancing.allocation import uniform_scale as uniform_scale
from hkmu.design.tolerancing.costs import DEFAULT_CLASSES as DEFAULT_CLASSES
from hkmu.design.tolerancing.costs import CostClass as CostClass
from hkmu.design.tolerancing.costs import Costs as Costs
from hkmu.design.tolerancing.costs import default_costs as default_costs
from hkmu.design.tolerancing.costs import error_class as error_class
from hkmu.design.tolerancing.costs import load_costs as load_costs
from hkmu.design.tolerancing.design import COST_UNIT as COST_UNIT
from hkmu.design.tolerancing.design import MC_ACCEPT_RTOL as MC_ACCEPT_RTOL
from hkmu.design.tolerancing.design import MC_SCREEN_EPS as MC_SCREEN_EPS
from hkmu.design.tolerancing.design import MC_SCREEN_MIN_SAMPLES as MC_SCREEN_MIN_SAMPLES
from hkmu.design.tolerancing.design import ToleranceDesign as ToleranceDesign
from hkmu.design.tolerancing.design import _mc_worst as _mc_worst
from hkmu.design.tolerancing.design import allocated_toml as allocated_toml
from hkmu.design.tolerancing.design import design_tolerances as design_tolerances
from hkmu.design.tolerancing.design import mc_candidate_rows as mc_candidate_rows
from hkmu.design.tolerancing.design import mc_candidate_sets as mc_candidate_sets
from hkmu.design.tolerancing.design import mc_estimate_bounds as mc_estimate_bounds
from hkmu.design.tolerancing.indices import P_OVER_RMS as P_OVER_RMS
from hkmu.design.tolerancing.indices import index_statistics as index_statistics
from hkmu.design.tolerancing.indices import norm_stat_gradient as norm_stat_gradient
from hkmu.design.tolerancing.indices import norm_stat_group_gradient as norm_stat_group_gradient
from hkmu.design.tolerancing.indices import norm_values as norm_values
from hkmu.design.tolerancing.indices import to_tolerance_gradient as to_tolerance_gradient
from hkmu.design.tolerancing.indices import variances as variances
from hkmu.design.tolerancing.maps import CALIBRATION_CAMPAIGN as CALIBRATION_CAMPAIGN
from hkmu.design.tolerancing.maps import CalibrationErrorMap as CalibrationErrorMap
from hkmu.design.tolerancing.maps import ToolErrorMap as ToolErrorMap
from hkmu.design.tolerancing.maps import calibration_map as calibration_map
from hkmu.design.tolerancing.maps import compensation_maps as compensation_maps
from hkmu.design.tolerancing.maps import tool_error_map as tool_error_map
from hkmu.design.tolerancing.paper_fit import FIT_REGULARISATION as FIT_REGULARISATION
from hkmu.design.tolerancing.paper_fit import PLAUSIBLE as PLAUSIBLE
from hkmu.design.tolerancing.paper_fit import PaperFigure as PaperFigure
from hkmu.design.tolerancing.paper_fit import PaperFit as PaperFit
from hkmu.design.tolerancing.paper_fit import PaperFitResult as PaperFitResult
from hkmu.design.tolerancing.paper_fit import _PaperModel as _PaperModel
from hkmu.design.tolerancing.paper_fit import fit_paper as fit_paper
from hkmu.design.tolerancing.paper_fit import paper_figures as paper_figures
from hkmu.design.tolerancing.paper_fit import paper_lists_apply as paper_lists_apply
from hkmu.design.tolerancing.paper_fit import paper_sets as paper_sets
from hkmu.design.tolerancing.paper_fit import tolerance_groups as tolerance_groups
from hkmu.design.tolerancing.report import ToleranceReport as ToleranceReport
from hkmu.design.tolerancing.report import tolerance_report as tolerance_report
from hkmu.design.tolerancing.sensitivity import Sensitivity as Sensitivity
from hkmu.design.tolerancing.sensitivity import sensitivities as sensitivities
from hkmu.statistics.gaussian_norm import PERCENTILE as PERCENTILE
