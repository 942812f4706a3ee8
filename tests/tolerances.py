"""Agreement tolerances, one table per backend (relative unless named *_abs)."""

from __future__ import annotations

from stackopt.residuals import DEFAULT_TOL, RESIDUALS

#: The residuals the grading reads (the schema, stackopt.residuals.RESIDUALS: one kind and
#: one scaling a name): an ``optimal`` result at the default ``tol`` has each at most this.
GRADED = dict.fromkeys(RESIDUALS, DEFAULT_TOL)

#: Closed-form LQ: recursion vs sparse solve vs batch formula.
LQ = {
    "recursion_vs_sparse": 1e-9,
    "batch_vs_recursion": 1e-7,  # the batch formula squares condition numbers
    "stationarity_rel": 1e-8,
}

#: Paper digits: the appendix prints 2 decimals (NOTES.md: J_{0:2} from rounded inputs).
PAPER = {
    "two_decimals_abs": 0.006,
    "J_first_segment_abs": 0.1,
    "J_abs": 0.01,
}

#: cvxpy/Clarabel QP backend (Clarabel run at 1e-12 gap/feasibility tolerances).
QP = {
    "vs_lq_rel": 1e-6,  # u_leader, u_follower, leader_cost against the closed form
    "vs_independent_rel": 1e-6,  # against scipy's bounded least squares / a numpy KKT solve
    "follower_vs_lq_rel": 1e-7,  # follower_response_qp with inactive limits vs the Riccati BR
    "kkt_rel": 1e-6,  # stationarity / complementarity, relative to the gradient's scale
    "feasibility_abs": 1e-7,
}

#: Global backend (SCIP at relative and absolute gaps 1e-6, its point refined on its piece).
GLOBAL = {
    "vs_lq_rel": 1e-6,  # u_leader, u_follower, leader_cost against the closed form
    "gap_rel": 1e-6,  # a cost against a proved bound: SCIP's gap limits (SCIP_DEFAULTS)
    "vs_published_rel": 1e-6,  # leader_cost against a published optimum (4-6 digits printed)
}

#: The follower's multipliers in the leader's problem (tests/test_duals.py).
DUALS = {
    "vs_published_rel": 1e-6,  # x, y, the price and F against a hand-derived / published optimum
    "kkt_rel": 1e-7,  # the reported multipliers in the follower's KKT rows, written out by hand
    "vs_clarabel_rel": 1e-6,  # unique multipliers against Clarabel's duals (its 1e-9 accuracy)
}

#: CasADi KKT backend (IPOPT at tol 1e-12, no bound relaxation).
CASADI = {
    "vs_lq_rel": 1e-6,  # u_leader, u_follower, leader_cost against the closed form
    "vs_qp_rel": 1e-6,  # leader constraints active: against the QP backend
    "follower_br_rel": 1e-5,  # u_follower against the follower's QP/convex program in cvxpy
    "kkt_rel": 1e-7,  # follower stationarity / complementarity, relative to the cost scale
    "feasibility_abs": 1e-8,
    "perturbation_rel": 1e-8,  # a perturbed leader plan may not be cheaper by more than this
}

#: Open-loop NonlinearGame (casadi: follower KKT + second-order check, IPOPT at 1e-12).
NONLINEAR_OL = {
    "feasibility_abs": 1e-8,     # bounds on the returned play (no bound relaxation in IPOPT)
    "rollout_abs": 1e-9,         # shooting states vs a rollout of the plans (defects ~ 1e-12)
    "perturbation_rel": 1e-9,    # a feasible perturbation of the follower's response may not be
                                 # cheaper by more than IPOPT's accuracy
    "study_cell_rel": 1e-9,      # a study cell vs the same open-loop solve called directly (the
                                 # same belief model and starts: only rounding may differ)
    "second_order_fails": 0.5,   # r = max(0, -lambda_min) / max|lambda| of a maximum: 1 when its
                                 # negative curvature is the largest one
}

#: Belief search (stackopt.search): certificate, bound vs cvxpy, gradients, inverse.
SEARCH = {
    "certificate": 1e-8,         # the agreement of the two code paths
    "bound_vs_cvxpy": 1e-6,      # clarabel's default accuracy on a small QP
    "bound_resimulated": 1e-9,   # QP value vs the plan re-played through solve()
    "gradient_vs_fd": 1e-5,      # CasADi AD vs central differences (step 1e-6)
    "inverse_rel": 1e-6,         # target reproduced by a belief of the family
    "nlp_abs": 1e-6,             # IPOPT optimum re-evaluated by numpy
}

#: Monte Carlo study (issue 4): fast kernel vs naive path, estimator residuals.
MONTECARLO = {
    "fast_vs_naive": 1e-9,      # the agreement target (relative)
    "true_residual_abs": 1e-9,  # true model's one-step residual (0 in exact arithmetic)
    "theory_rel": 1e-9,         # optimality inequalities (true belief lowest where theory says so)
}

#: Exact derivatives of convex-game belief updates (stackopt.backends.casadi.sensitivity).
SENSITIVITY = {
    "fd_step": 1e-5,             # central-difference step of the reference gradient
    "exact_vs_fd": 1e-5,         # the brief's agreement (relative to max(1, |fd|_inf))
    "exact_vs_lq": 1e-7,         # implicit differentiation vs AD of the LQ closed form
    "value_vs_lq": 1e-9,
    "value_vs_simulate": 1e-10,  # the same IPOPT solves as simulate_belief_update
    "closed_form": 1e-9,         # NLP derivatives against hand-derived ones (IPOPT tol 1e-12)
    "search_exact_vs_fd": 1e-6,  # best costs of the two gradient modes from the same starts
}

#: The shared play-and-check pipeline (stackopt.pipeline.realize): any backend, graded optimal.
PIPELINE = {
    "optimal_vs_reference": 1e-6,  # an optimal result against the independent sparse KKT solve
    "appendix_exact_abs": 5e-4,    # the appendix costs at their exact digits
    "appendix_state_abs": 5e-5,    # x_3 of App. B
    "fse_perturbation_rel": 1e-10,  # a perturbed FSE leader gain may not be cheaper than this
    "fused_check": 1e-12,          # PlayCheck's one product vs the separate equations: rounding
}

#: The one-follower LQ closed forms (stackopt.lq) against themselves and stackopt.lq.reference.
LQCORE = {
    "same_operations": 1e-14,     # time-varying / batched calls doing the very same operations
    "batched_vs_single": 1e-9,    # stacks (Woodbury OLSE step) vs single games (gesv step)
    "core_vs_reference": 1e-9,    # recursions vs the sparse TPBVP / KKT solves
    "fb_vs_reference": 1e-8,      # FB recursions vs rollout values and least squares
}

#: Static bilevel problems (stackopt.Bilevel) against published best-known values.
BILEVEL = {
    "best_rel": 1e-3,            # the "reaches the best-known value" (relative, floor 1)
    "reach_fraction": 0.9,       # of the published set, with starts=8
    "feasibility_abs": 1e-6,     # constraints at the returned point, relative to max(1, |v|)
    "follower_gap_rel": 1e-6,    # f(x, y) above the independent follower optimum
    "value_abs": 1e-6,           # a hand-derived optimum (IPOPT at 1e-12, Scholtes to 1e-8)
    "not_worse_abs": 1e-9,       # multistart keeps a start no worse than the first
    "qp_vs_casadi_rel": 1e-7,    # leader cost of the two backends (affine response, KKT)
    "plan_abs": 1e-6,            # x or u_leader of the two backends, or on an active bound
    "ipopt": 1e-12,              # the independent follower solve's IPOPT tolerance
}

#: Iterated-LQ feedback backend (ilq): exact on LQ data, fixed points on general games.
ILQ = {
    "vs_fse_rel": 1e-8,          # the agreement with the closed-form FSE (relative)
    "affine_vs_lqcore_rel": 1e-10,  # the affine recursion on LQ data against lqcore.fse
    "certificate_rel": 1e-6,     # policies vs the second code path's LQ-FSE of the
                                 # approximation (the pipeline grades at tol = 1e-7)
    "replay_rel": 1e-12,         # leader_policy / follower_policy replay the nominal play
    "belief_copy_rel": 1e-6,     # a belief equal to the truth but another object: the TRUE
                                 # follower's response is a second iteration, stopped at the
                                 # backend's tolerance (residual 1e-7), not the same numbers
    "feasibility_abs": 1e-7,     # constraint violation on the returned play
    "warm_vs_cold_rel": 1e-4,    # a constrained game solved from a warm start and cold: two
                                 # augmented-Lagrangian runs stopped at tol from different
                                 # starts, their smoothed multipliers biased differently
                                 # (measured 1e-7 .. 1e-5 on the pendulum's bounds)
    "dp_order_min": 0.8,         # the gap to DP is O(eps) (the LQ approximations drop the
                                 # dynamics' second derivatives, of size eps): a fitted order of
                                 # at least 0.8 over eps = 0.2 .. 0.025 (1 in theory)
    "dp_grid_fraction": 0.01,    # DP's own error (closed form at eps = 0, two resolutions)
                                 # below 1 % of the smallest gap: the fit measures the solver
}

#: Costs with linear and cross terms (tests/test_quadratic_terms.py).
TERMS = {
    "hand_abs": 1e-12,            # the one-stage game solved by hand: closed form, exact digits
    "cost_rel": 1e-13,            # cost evaluation against the stage formula written out
    "stage_gradient_rel": 1e-9,   # FB deviation gradients by unit central differences
                                  # (exact for quadratics), relative to the cost-to-go values
}

#: Several followers (stackopt.lq) against the sparse KKT / rollout second paths.
FOLLOWERS = {
    # the O(T) sweeps vs one sparse LU of the whole KKT system: both backward stable,
    # but with rho(A) = 3.5 over T = 100 the KKT system's condition number reaches
    # 1e50 and its solve keeps ~1e-10 of the plan's scale (measured 2.5e-10 at n = 8)
    "ol_vs_kkt": 1e-8,
    # the reference's vec-form stage Nash and rollout-summed values drift on large gains:
    # 7e-8 on gains of size 2e2 (n = 2, two followers, T = 6), where the reference's gains
    # leave residuals of 1e-10 in the DP equations and the recursion's 1e-16
    "fb_vs_reference": 1e-6,
    "k1_vs_lqcore": 1e-10,       # the k-follower code at k = 1 vs the two-player code
    "nash_vs_best_response": 1e-9,  # each follower's play vs its own Riccati BR to the rest
    # casadi's IPOPT fallback on the followers' KKT QP: an interior-point solve to IPOPT's
    # tol = 1e-12 (IPOPT_DEFAULTS), not a direct solve; a stable game, n = 4, T = 8
    "ipopt_vs_kkt": 1e-10,  # measured 2e-14
    # bounded followers (casadi's MPCC homotopy, IPOPT tol 1e-12, last epsilon 1e-8) vs
    # scipy's BVLS best response and the LQ closed form: measured 2e-11 (n = 3, T = 8)
    "bounded_vs_lsq": 1e-7,
    # a general game's joint MMAE (ilq / casadi responses, tol 1e-7 fixed points and IPOPT
    # at 1e-12) vs the lq closed forms on the same LQ game: measured 2e-16 (n = 2, T = 6)
    "general_estimator": 1e-6,
    # S_c = G H G^T from the Woodbury factors vs the blocks B^j (R^j)^{-1} B^jT: products
    # of R and its inverse (R of condition <= 1e2 in the random games), rounding ~1e-15
    "low_rank_factors": 1e-12,
    # the sweep's exact 1-norm rcond (from the M_t^{-1} of its gesv) vs numpy's cond(M_t, 1)
    # (its own inverse): both inverses are accurate to cond(M_t) * eps, cond <= 1e3 here
    "pivot_rcond_rel": 1e-9,
}

#: casadi with k followers on general games (tests/test_followers_general.py).
FOLLOWERS_GENERAL = {
    # each TRUE follower's play vs its own QP in cvxpy/Clarabel (gaps 1e-12): the MPCC
    # homotopy ends at epsilon = 1e-12, a bound active at a small multiplier leaves the
    # control off by about epsilon / multiplier
    "vs_cvxpy": 1e-6,
    # the plan vs the numpy closed form of its MPCC piece (active sets fixed), and the
    # piece's dual / primal feasibility, relative to the multipliers' / rows' scale
    "vs_piece": 1e-6,
    # a perturbation of a nonlinear follower's response may not lower its cost by more
    # than IPOPT's accuracy (tol 1e-12) on costs of size 1
    "perturbation_rel": 1e-9,
}

#: The two-driver collision problem and the k-follower simulations (tests/test_followers_sim.py).
TWO_DRIVERS = {
    # PSD: eigenvalues of matrices with entries of order 1 are exact to ~1e-15
    "psd_abs": 1e-12,
    # the followers' condensed OL Nash system must be far from singular: its 2-norm
    # condition number at T = 20 (double integrators, no instability) is 2e4 to 3e4
    "nash_cond_max": 1e8,
    # a k-follower simulation vs the same solves concatenated by hand: same code, the
    # only difference is which arrays the numbers travel through (exact in practice)
    "concatenated_rel": 1e-12,
    # the OL lower bound's QP value vs its plan re-played through solve(): two
    # numerically different paths of the same number (as SEARCH["bound_resimulated"])
    "bound_resimulated": 1e-8,
    # a bound below a simulated cost, relative slack for the rounding of both
    "bound_below_rel": 1e-9,
    # a cost summed here from its definition vs the library's sum: same terms, other order
    "cost_by_hand_rel": 1e-10,
    # FB re-solved at tau under the same beliefs vs one solve: equal in exact arithmetic
    # (time consistency); the two recursions over [tau, T] round differently
    "fb_time_consistent_rel": 1e-9,
    # the true hypothesis's one-step prediction residual, relative to the state's size:
    # zero in exact arithmetic (it is the realized play's own response)
    "true_prediction_rel": 1e-8,
    # the search's best cost vs its re-simulation through the sparse TPBVP solve
    # (as SEARCH["certificate"])
    "search_resimulated_rel": 1e-9,
}

#: The iterated-LQ solver with k followers (ilq backend).
ILQ_FOLLOWERS = {
    "vs_dp_rel": 1e-10,          # the affine k-follower step against DP by simulated
                                 # costs-to-go and central differences (unit steps, exact on
                                 # quadratics; measured 5e-14 with rho up to 3.5)
}

#: Conditioning of the k-follower feedback closed form (tests/test_conditioning_followers.py).
CONDITIONING = {
    # The relative change of A applied by the perturbation test.
    "perturbation": 1e-12,
    # An optimal result has followers_sensitivity = kappa * eps <= tol = 1e-7, so a
    # change 1e-12 of A moves its gains by kappa * 1e-12 <= 1e-7 / eps * 1e-12 = 4.5e-4 to
    # first order (kappa measured along one probe; another direction of the same size
    # may move them a few times more): 1e-2 is that bound with room for the direction,
    # and still 1e10 below the O(1) moves of the ill-conditioned games it must catch.
    "gains_moved": 1e-2,
    # the costs of the rolled-out play move with the gains (and with A through the rollout)
    "costs_moved": 1e-2,
    # the sweep's tangent vs central differences (step 1e-7 relative: truncation ~1e-14
    # times the third derivative, rounding ~eps / 1e-7 = 2e-9 of kappa)
    "tangent_vs_fd": 1e-5,
}

#: RecedingHorizon (tests/test_receding_horizon.py).
RECEDING = {
    "vs_reference_rel": 1e-8,        # a closed loop against the independent references' (the
                                     # sparse OLSE KKT solve, the FSE by backward induction on
                                     # rollout values), unstable windows included
    "probability_abs": 1e-10,        # the MMAE's probabilities against textbook Bayes on the
                                     # references' one-step predictions
    "warm_vs_cold_rel": 1e-6,        # the unicycle's ilq closed loop warm and cold: two
                                     # fixed-point iterations stopped at tol 1e-7
    "casadi_vs_reference_rel": 1e-6, # the casadi backend's OL plans (IPOPT) against the LQ
                                     # reference (CASADI's vs_lq_rel)
}

#: The continuous intention estimator in the loop (tests/test_online_estimator.py).
ONLINE = {
    "recovery": 1e-6,  # the brief's target: the truth from noiseless play, relative
}
