"""Settings of the pose stage (RANSAC PnP initialisation and SA-LMPE).

Defaults are the authors' (conventions.md, "The authors' settings") except where the
paper's text and their code disagree: then the paper wins and the code's choice is a
setting (``huber_scale``, ``confidence_gate``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from jaxpose.errors import JaxposeInputError


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    # RANSAC PnP initialisation.
    conf_threshold: float = 0.23
    ransac_reproj_px: float = 3.0
    ransac_iterations: int = 1000
    # Hypotheses are drawn from all minimal sets (3 landmarks, one candidate each) in an
    # order fixed by this seed (a numpy Generator; reruns and batch order do not change a
    # pose), at most ransac_iterations of them; sampling stops once an all-inlier set has
    # been drawn with probability ransac_confidence.
    ransac_confidence: float = 0.999
    ransac_seed: int = 0
    # Distance prior: a hypothesis whose body origin's depth t_z (metres) lies outside this
    # range is discarded before scoring (None: no absolute range). A per-image range
    # (ransac_pnp's depth_range, e.g. depth_prior.box_depth_range from the detector's box)
    # narrows it. SPEED's range is ~3-50 m, SPEED+'s ~2-10 m.
    ransac_depth_range_m: tuple[float, float] | None = (0.5, 500.0)
    # box_depth_range's factor on its bounds (min / slack, max * slack) for the detector's
    # box error (and the first-order treatment of perspective).
    ransac_depth_slack: float = 1.5
    # SA-LMPE's starting set (H_0). False: every finite landmark, as in the paper. True: where
    # RANSAC's pose is valid, its consensus set only (the rest excluded from the start): with
    # many mixed-up landmarks the early, wide rounds let them pull the pose to the flipped
    # one. (docs/results.md: "2026-12-16 17:50 — more data, longer training, SA-LMPE's start")
    refine_from_inliers: bool = False
    # Algorithm 1 schedule.
    delta0: float = 5.0
    eps0: float = 50.0
    delta_min: float = 1.0
    eps_min: float = 4.0
    lambda_delta: float = 0.7
    lambda_eps: float = 0.7
    t_max: int = 10
    # The authors' code drops a point only if it is also unconfident; the paper does not.
    confidence_gate: bool = False
    gate_confidence: float = 0.8
    # 0: the paper's hard outlier mask (keep a point iff its residual <= eps). > 0: a C^1
    # step from 1 to 0 over eps -+ this many px, so that the refined pose, hence the score,
    # is a differentiable function of eps0 and lambda_eps (schedule tuning); far points still
    # get exactly 0.
    mask_softness_px: float = 0.0
    # "delta": Ceres HuberLoss(delta), quadratic up to delta px (the paper's L_delta).
    # "delta_squared": HuberLoss(delta^2), quadratic up to delta^2 px (the authors' code).
    huber_scale: Literal["delta", "delta_squared"] = "delta"
    # Weight each point's loss by its heatmap confidence (not in the paper).
    confidence_weighting: bool = False
    # Levenberg-Marquardt.
    # The batch runs as long as its slowest image, so each round's LM is bounded; later rounds
    # continue from the earlier ones. The time is linear in it. On the benchmark's 2000-image
    # fold (bench_refine --steps-sweep) mean S at 3, 4 and 5 is within 0.5% of its value at 30
    # (at 2: 1.4%), the worst image's pose 0.02 rad away; 3 is the fastest within 0.5%.
    # (Tolerances much below 1e-8 are not met: at the minimum, float64 noise in the loss makes
    # LM reject its steps until max_lm_steps.)
    max_lm_steps: int = 3
    # The final round runs to LM's tolerance (the implicit adjoint differentiates its
    # optimality condition, which holds only at its optimum): Newton steps with the robust
    # loss's curvature (lmpe.polish), at most this many (0: none), before its LM. Sized from
    # measurements (bench_refine --polish-sweep, 2000 images): lm_converged 17% / 86% / 95% /
    # 98.7% / 100% at 0 / 2 / 3 / 4 / 10 steps, the same mean S from 4 on. Under vmap the loop runs
    # until the slowest image stops (9 steps for 2 of the 2000), so 4 costs about half of 10.
    polish_steps: int = 4
    rtol: float = 1e-8
    atol: float = 1e-8
    dtype: Literal["float64", "float32"] = "float64"
    # "implicit": optimistix ImplicitAdjoint (differentiate the optimality condition of
    # the final round); "unrolled": reverse-mode autodiff through every LM step.
    adjoint: Literal["implicit", "unrolled"] = "implicit"
    # Validity of a pose (SALMPEResult.valid; the same criteria, jaxpose.pose.validity, serve
    # RANSAC's poses on the NumPy side). A pose is usable iff it is finite and, over the
    # landmarks it keeps: at least valid_min_points of them (6: a mixed-up set rarely has 6
    # mutually consistent points, 4 would leave 2 redundant coordinates); spread out in the
    # image, the RMS distance from their centroid along the thinnest direction at least
    # valid_min_spread_px (not coincident or collinear); every one at a depth within
    # [valid_min_depth_m, valid_max_depth_m] (SPEED's range is ~3-50 m: widen it for other
    # data); the Jacobi-scaled Gauss-Newton matrix J^T J of the pose's 6 parameters with a
    # condition number at most valid_max_condition; the RMS of their reprojection errors at
    # most valid_max_rms_px. (Condition numbers on bench_refine's fold, 4-25 m, at the true
    # poses: median 54, max 575; coincident or collinear points: ~1e16.)
    valid_min_points: int = 6
    valid_min_spread_px: float = 1.0
    valid_min_depth_m: float = 0.5
    valid_max_depth_m: float = 500.0
    valid_max_condition: float = 1e8
    valid_max_rms_px: float = 10.0
    # Fallback for untrusted poses (not in the paper): a refined pose flagged invalid whose
    # projected model box (grown by landmarks.margin) has an IoU below this with the box of the
    # predicted landmarks gets its translation fitted to that box where that brings it nearer,
    # its rotation kept (jaxpose.pose.box_fit): on four points SA-LMPE can slide such a pose
    # along the line of sight to two or three times the distance. 0: off. Applied after
    # SA-LMPE by cv_fold's refine stage, predict_test and experiments.refine (given the
    # frame's size); salmpe() itself has no landmarks' box and frame, and ignores it.
    box_fallback_iou: float = 0.0
    # The attitude vote of the view voters (heatmaps.view_voters; jaxpose.pose.vote): poses
    # whose rotations lie within this angle (radians) of each other support each other. Applied
    # by cv_fold's refine stage and predict_test; salmpe() and experiments.refine have one pose
    # per image and ignore it.
    vote_tol_rad: float = 0.3

    def __post_init__(self):
        choices = {
            "huber_scale": ("delta", "delta_squared"),
            "dtype": ("float64", "float32"),
            "adjoint": ("implicit", "unrolled"),
        }
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise JaxposeInputError(f"pose.{key} must be one of {allowed}, got {getattr(self, key)!r}")
        positive = ("vote_tol_rad", "delta0", "eps0", "delta_min", "eps_min", "ransac_reproj_px", "rtol", "atol",
                    "valid_min_depth_m", "valid_max_condition", "valid_max_rms_px")
        for key in positive:
            if not getattr(self, key) > 0:
                raise JaxposeInputError(f"pose.{key} must be > 0, got {getattr(self, key)!r}")
        for key in ("mask_softness_px", "valid_min_spread_px", "polish_steps"):
            if not getattr(self, key) >= 0:
                raise JaxposeInputError(f"pose.{key} must be >= 0, got {getattr(self, key)!r}")
        if not self.valid_max_depth_m > self.valid_min_depth_m:
            raise JaxposeInputError(
                f"pose.valid_max_depth_m ({self.valid_max_depth_m!r}) must exceed pose.valid_min_depth_m "
                f"({self.valid_min_depth_m!r})"
            )
        if not self.valid_min_points >= 4:
            raise JaxposeInputError(f"pose.valid_min_points must be >= 4 (a pose needs 4 points), got {self.valid_min_points!r}")
        if not self.ransac_depth_slack >= 1:
            raise JaxposeInputError(f"pose.ransac_depth_slack must be >= 1, got {self.ransac_depth_slack!r}")
        if not 0 < self.ransac_confidence < 1:
            raise JaxposeInputError(f"pose.ransac_confidence must be in (0, 1), got {self.ransac_confidence!r}")
        if self.ransac_depth_range_m is not None and not 0 <= self.ransac_depth_range_m[0] < self.ransac_depth_range_m[1]:
            raise JaxposeInputError(
                f"pose.ransac_depth_range_m must be (min, max) with 0 <= min < max, got {self.ransac_depth_range_m!r}"
            )
        if not 0 <= self.box_fallback_iou <= 1:
            raise JaxposeInputError(f"pose.box_fallback_iou must be in [0, 1] (0: off), got {self.box_fallback_iou!r}")
        for key in ("lambda_delta", "lambda_eps"):
            if not 0 < getattr(self, key) <= 1:
                raise JaxposeInputError(f"pose.{key} must be in (0, 1], got {getattr(self, key)!r}")
        for key in ("t_max", "max_lm_steps", "ransac_iterations"):
            if not getattr(self, key) >= 1:
                raise JaxposeInputError(f"pose.{key} must be >= 1, got {getattr(self, key)!r}")
