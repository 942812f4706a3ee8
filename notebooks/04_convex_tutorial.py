# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Your own convex game: actuator limits, two backends, a non-quadratic cost
#
# This tutorial builds an open-loop Stackelberg game from scratch as a
# `stackopt.ConvexGame` (no `LQGame` behind it): time-varying dynamics and
# actuator limits on BOTH players. It then
#
# 1. shows which backend accepts which configuration (`accepts` and the errors),
# 2. solves the configurations that `casadi` and `qp` both handle with both and
#    checks that they agree to 1e-6,
# 3. solves the full game (the leader anticipates the follower's limits) and a
#    non-quadratic variant with `casadi` only, and checks the results
#    independently,
# 4. plots the states and both controls with their limits
#    (`stackopt.plotting.plot_trajectory`).
#
# With `STACKOPT_NOTEBOOK_SMALL=1` (the test suite) the horizon is shorter.

# %%
# %matplotlib inline
import os
import warnings

import casadi as ca
import cvxpy as cp
import numpy as np

import stackopt as so
from stackopt.backends import get_backend
from stackopt.games.convex import ConvexGame
from stackopt.games.player import PlayerModel
from stackopt.plotting import plot_trajectory

SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"
T = 20 if SMALL else 40

# %% [markdown]
# ## 1. The game
#
# A cart (position $p$, velocity $v$) pushed by two players with a sampling
# time $\Delta = 0.2$: the leader's actuator loses efficiency over the horizon
# (a time-varying $B^L_t$), the follower acts through its own input matrix,
#
# $$x_{t+1} = \begin{bmatrix}1 & \Delta\\ 0 & 1\end{bmatrix} x_t
#   + B^L_t u^L_t + B^F u^F_t, \qquad
#   B^L_t = (1 - 0.4\,t/T) \begin{bmatrix}\Delta^2/2\\ \Delta\end{bmatrix}, \quad
#   B^F = \begin{bmatrix}0\\ \Delta\end{bmatrix}.$$
#
# The leader wants the cart at rest at the origin; the follower mostly wants a
# small velocity. Both costs are $x^\top Q x + u^\top R u$ of the player's own
# control (`PlayerModel.from_quadratic`), and both players have actuator
# limits: $|u^L_t| \le 1.5$, $|u^F_t| \le 0.5$, at every stage $t = 0..T-1$
# (constraints are stage constraints; there is no constraint on $x_T$).

# %%
dt = 0.2
A = np.array([[1.0, dt], [0.0, 1.0]])
B_leader = np.stack([(1 - 0.4 * t / T) * np.array([[dt ** 2 / 2], [dt]]) for t in range(T)])
B_follower = np.array([[0.0], [dt]])
U_LEADER, U_FOLLOWER = 1.5, 0.5

leader_cost = so.QuadraticCost(Q=np.diag([4.0, 0.5]), R=[[0.2]], Q_terminal=np.diag([40.0, 10.0]))
follower_cost = so.QuadraticCost(Q=np.diag([0.1, 2.0]), R=[[1.0]],
                                 Q_terminal=np.diag([0.0, 1.0]))
leader = PlayerModel.from_quadratic(leader_cost, "leader",
                                    u_lower=[-U_LEADER], u_upper=[U_LEADER])
follower = PlayerModel.from_quadratic(follower_cost, "follower",
                                      u_lower=[-U_FOLLOWER], u_upper=[U_FOLLOWER])
game = ConvexGame(A, B_leader, B_follower, leader, follower, horizon=T)
x0 = np.array([-4.0, 1.0])
print(f"n = {game.n}, m_L = {game.m_leader}, m_F = {game.m_follower}, T = {game.horizon}, "
      f"time-varying: {game.time_varying}")

# %% [markdown]
# ## 2. How the backends solve it
#
# **KKT substitution (`casadi`).** For a fixed leader plan the follower solves
# a convex problem, so its best response is characterized by its KKT
# conditions. With the follower's Lagrangian
#
# $$\mathcal L^F = J^F + \sum_t p_{t+1}^\top (A_t x_t + B^L_t u^L_t + B^F_t u^F_t
#   - x_{t+1}) + \lambda_t^\top g_t(x_t, u^F_t),$$
#
# the leader minimizes $J^L$ over its plan AND the follower's variables
# $(x, u^F, p, \lambda)$ subject to stationarity
# $\nabla_{u^F_t} \mathcal L^F = 0$, $\nabla_{x_t} \mathcal L^F = 0$, the
# dynamics, $g_t \le 0$, $\lambda_t \ge 0$ and complementarity
# $\lambda_{t,i} g_{t,i} = 0$: one single-level problem, posed symbolically in
# CasADi (multiple shooting) and solved by IPOPT.
#
# **Homotopy.** Complementarity makes this an MPCC, on which IPOPT's
# constraint qualifications fail. The backend solves Scholtes' relaxation
# $\lambda_{t,i} g_{t,i} \ge -\varepsilon$ for a decreasing schedule
# $\varepsilon = 10^{-1}, 10^{-2}, 10^{-4}, 10^{-6}, 10^{-8}$ (option
# `schedule=`), each solve warm-started from the previous one. A schedule that
# stops early leaves the belief's complementarity at about the last
# $\varepsilon$: the result is then `optimal_inaccurate`, with a warning.
# Without follower inequalities there is no complementarity: one smooth NLP.
#
# **Affine best response (`qp`).** A quadratic follower WITHOUT inequalities
# has an affine best response; substituting it leaves the leader a convex QP
# (cvxpy + Clarabel), leader constraints included. So `qp` accepts this game
# (quadratic players, bounds only) but cannot let the leader *anticipate* the
# follower's limits: it needs a belief without inequalities. The TRUE follower
# may still have its limits: its response to the plan is a QP too.
#
# | configuration | leader plans against | `casadi` | `qp` |
# |---|---|---|---|
# | (a) limited leader, unlimited follower | the truth | yes | yes |
# | (b) both limited, naive leader | the follower without its limits | yes | yes |
# | (c) both limited, anticipating leader | the truth (with limits) | yes (MPCC) | no |
# | (d) non-quadratic costs | the truth | yes | no |

# %%
unlimited = follower.with_constraints(u_lower=None, u_upper=None)
game_a = game.with_follower(unlimited)
for name in so.available_backends():
    print(f"{name:>6} accepts the game: {get_backend(name).accepts(game, 'open_loop')}")
try:
    so.solve(game, x0, backend="qp")  # (c): the belief defaults to the limited truth
except so.GameError as err:
    print("qp, configuration (c):", err)

# %% [markdown]
# ## 3. Where both apply, they agree
#
# For (a) and (b) we solve with both backends and compare the leader's plan,
# the follower's realized controls and the leader's cost (relative to their
# size). The bar is 1e-6.

# %%
def rel_err(a, b):
    """Max-abs difference relative to the size of ``b``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


configs = {"(a) limited leader": (game_a, None), "(b) naive leader": (game, unlimited)}
solved = {}
for label, (g, belief) in configs.items():
    res = {name: so.solve(g, x0, backend=name, belief=belief) for name in ("casadi", "qp")}
    c, q = res["casadi"], res["qp"]
    assert c.status is so.Status.OPTIMAL and q.status.ok, (c.status, q.status)
    errs = {"u_leader": rel_err(c.u_leader, q.u_leader),
            "u_follower": rel_err(c.u_follower, q.u_follower),
            "leader_cost": abs(c.leader_cost - q.leader_cost) / abs(q.leader_cost)}
    print(f"{label}: J^L casadi {c.leader_cost:.6f}, qp {q.leader_cost:.6f}; "
          + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
    assert max(errs.values()) <= 1e-6, errs
    solved[label] = c
# the limits really bind: otherwise this would only compare unconstrained games
assert np.isclose(np.max(np.abs(solved["(a) limited leader"].u_leader)), U_LEADER, atol=1e-8)
assert np.isclose(np.max(np.abs(solved["(b) naive leader"].u_follower)), U_FOLLOWER, atol=1e-8)

# %% [markdown]
# ## 4. The anticipating leader (casadi only)
#
# In (c) the leader knows the follower's limits, so the follower's best
# response is no longer affine: this is the MPCC of section 2. We check the
# result without the backend: the follower's own QP solved by cvxpy at the
# leader's plan reproduces `u_follower`, and knowing the limits cannot cost the
# leader more than planning as in (b).

# %%
def solve_clarabel(problem):
    """Solve a cvxpy problem with Clarabel, tight first (exp cones may need a looser gap)."""
    for tol in (1e-12, 1e-10, 1e-8):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
            problem.solve(solver="CLARABEL", tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol)
        if problem.status == "optimal":
            return
    raise RuntimeError(f"cvxpy status {problem.status}")


full = so.solve(game, x0, backend="casadi")
print(full.status, full.stats.method, [h["eps"] for h in full.stats.extra["homotopy"]])
print({k: f"{v:.1e}" for k, v in full.residuals.items()})


def follower_qp(u_leader):
    """The follower's best response to a leader plan, by cvxpy (independent of stackopt)."""
    x, u = cp.Variable((T + 1, 2)), cp.Variable((T, 1))
    cons = [x[0] == x0, cp.abs(u) <= U_FOLLOWER]
    cons += [x[t + 1] == A @ x[t] + B_leader[t] @ u_leader[t] + B_follower @ u[t]
             for t in range(T)]
    Q, R, QT = follower_cost.Q, follower_cost.R, follower_cost.Q_terminal
    obj = sum(cp.quad_form(x[t], Q) + cp.quad_form(u[t], R) for t in range(T))
    solve_clarabel(cp.Problem(cp.Minimize(obj + cp.quad_form(x[T], QT)), cons))
    return np.asarray(u.value)


print("u_follower vs cvxpy:", f"{rel_err(full.u_follower, follower_qp(full.u_leader)):.1e}")
assert rel_err(full.u_follower, follower_qp(full.u_leader)) <= 1e-5
naive = solved["(b) naive leader"]
print(f"J^L anticipating {full.leader_cost:.4f} <= naive {naive.leader_cost:.4f}")
assert full.leader_cost <= naive.leader_cost + 1e-9

# A schedule stopped at eps = 0.1 is flagged, not passed off as optimal:
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    short = so.solve(game, x0, backend="casadi", schedule=[1e-1])
print(short.status, caught[0].message if caught else "")
assert short.status is not so.Status.OPTIMAL

# %% [markdown]
# ## 5. A non-quadratic game (casadi only)
#
# Costs are Python functions of CasADi symbols: here the leader tracks a
# moving target $r_t$ with a pseudo-Huber penalty (quadratic near the target,
# linear far from it, so a large initial error does not dominate), and the
# follower pays a log-cosh velocity cost, $\log\cosh(v)$ (smooth, convex). The
# limits stay the same. `qp` does not accept these costs; `casadi` checks the
# follower's convexity on the Hessian of its Lagrangian at the solution.

# %%
def pseudo_huber(z, delta=0.5):
    """Smooth Huber penalty: z^2 / 2 near 0, delta |z| far away."""
    return delta ** 2 * (ca.sqrt(1 + (z / delta) ** 2) - 1)


def target(t):
    """The leader's moving target: a sine of period 8 s (40 steps)."""
    return np.sin(2 * np.pi * t * dt / 8.0)


huber_leader = PlayerModel(
    stage_cost=lambda x, uL, uF, t: pseudo_huber(x[0] - target(t)) + 0.1 * ca.sumsqr(uL),
    terminal_cost=lambda x: 10 * pseudo_huber(x[0] - target(T)) + ca.sumsqr(x[1]),
    u_lower=[-U_LEADER], u_upper=[U_LEADER])
logcosh_follower = PlayerModel(
    stage_cost=lambda x, uL, uF, t: 2 * ca.log(ca.cosh(x[1])) + ca.sumsqr(uF),
    terminal_cost=lambda x: ca.log(ca.cosh(x[1])),
    u_lower=[-U_FOLLOWER], u_upper=[U_FOLLOWER])
game_d = ConvexGame(A, B_leader, B_follower, huber_leader, logcosh_follower, horizon=T)
print("qp accepts:", get_backend("qp").accepts(game_d, "open_loop"))
nonquad = so.solve(game_d, x0, backend="casadi")
print(nonquad.status, {k: f"{v:.1e}" for k, v in nonquad.residuals.items()})
assert nonquad.status is so.Status.OPTIMAL
assert max(nonquad.residuals[k] for k in ("follower_stationarity", "complementarity",
                                          "follower_feasibility", "leader_feasibility")) <= 1e-7

# Independent check: the follower's own convex program in cvxpy at the leader's plan
# (log cosh(v) = logsumexp(v, -v) - log 2).
x, u = cp.Variable((T + 1, 2)), cp.Variable((T, 1))
cons = [x[0] == x0, cp.abs(u) <= U_FOLLOWER]
cons += [x[t + 1] == A @ x[t] + B_leader[t] @ nonquad.u_leader[t] + B_follower @ u[t]
         for t in range(T)]
lse = [cp.log_sum_exp(cp.hstack([x[t, 1], -x[t, 1]])) for t in range(T + 1)]
obj = sum(2 * lse[t] + cp.sum_squares(u[t]) for t in range(T)) + lse[T]
solve_clarabel(cp.Problem(cp.Minimize(obj), cons))
print("u_follower vs cvxpy:", f"{rel_err(nonquad.u_follower, u.value):.1e}")
assert rel_err(nonquad.u_follower, u.value) <= 1e-5

# %% [markdown]
# ## 6. Trajectories
#
# States and both controls for the configurations, with the actuator limits
# drawn as dashed lines (the follower of (a) has no limits; in (b) it brakes
# at its limit instead of as hard as the naive leader expected, and the cart
# overshoots; the anticipating leader (c) brakes itself).

# %%
runs = {"(a) limited leader": solved["(a) limited leader"], "(b) naive leader": naive,
        "(c) anticipating": full, "(d) non-quadratic": nonquad}
fig = plot_trajectory(runs, states=[0], state_labels=["$p_t$", "$v_t$"])
fig.axes[0].plot(np.arange(T + 1), [target(t) for t in range(T + 1)], "k:", lw=1,
                 label="target (d)")
for ax, lim in ((fig.axes[1], U_LEADER), (fig.axes[2], U_FOLLOWER)):
    for sign in (-1, 1):
        ax.axhline(sign * lim, color="gray", ls="--", lw=1)
fig.axes[0].legend(fontsize=7)
fig
