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
# # Static bilevel problems in five minutes
#
# A bilevel program
#
# $$\min_{x, y} F(x, y) \ \text{s.t.}\ G(x, y) \le 0,\quad
#   y \in \arg\min_{y'} \{ f(x, y') : g(x, y') \le 0,\ h(x, y') = 0 \}$$
#
# is a `stackopt.Bilevel`: the objectives and constraints are Python functions
# of CasADi symbols `x` (the leader's decision) and `y` (the follower's), bounds
# are `(lower, upper)` pairs. `stackopt.solve(problem)` needs no `x0`. The
# lower level must be convex in `y` for each `x` (an LP is fine: its KKT
# conditions are necessary and sufficient; a non-unique response follows the
# optimistic convention). Below: classic textbook problems with linear,
# quadratic and convex nonlinear lower levels, solved by `casadi` (KKT
# conditions, Scholtes homotopy) and, where the lower level is an
# equality-constrained QP, by `qp` too (the affine response substituted), and
# checked against their published optima.

# %%
import casadi as ca
import numpy as np

import stackopt as so


# %% [markdown]
# ## A linear lower level: Bard (1991), F* = -12 at (4, 4)
#
# The leader minimizes $x - 4y$; the follower minimizes $y$ subject to four
# linear rows. One start from zero finds a local solution; eight seeded starts
# (uniform within the bounds, the follower starting on its own response) find
# the global one. `stats.extra["starts"]` says how the starts went.

# %%
bard = so.Bilevel(
    1, 1,
    leader_objective=lambda x, y: x[0] - 4 * y[0],
    follower_objective=lambda x, y: y[0],
    follower_constraints=lambda x, y: [-x[0] - y[0] + 3, -2 * x[0] + y[0],
                                       2 * x[0] + y[0] - 12, 3 * x[0] - 2 * y[0] - 4],
    leader_bounds=([0], [10]), follower_bounds=([0], [10]))
one = so.solve(bard)
many = so.solve(bard, starts=8)
print(f"one start: F = {one.leader_cost:.4f} at x = {one.u_leader}, y = {one.u_follower}")
print(many.summary())
assert abs(many.leader_cost - (-12.0)) < 1e-6 and many.status.value == "optimal"

# %% [markdown]
# ## A quadratic lower level: Shimizu & Aiyoshi (1981), F* = 225
#
# Two leader and two follower variables; the leader's own constraints are
# linear in x, the follower tracks x inside a box.

# %%
sa = so.Bilevel(
    2, 2,
    leader_objective=lambda x, y: (x[0] - 30) ** 2 + (x[1] - 20) ** 2 - 20 * y[0] + 20 * y[1],
    follower_objective=lambda x, y: (x[0] - y[0]) ** 2 + (x[1] - y[1]) ** 2,
    leader_constraints=lambda x, y: [-x[0] - 2 * x[1] + 30, x[0] + x[1] - 25],
    leader_bounds=([0, 0], [25, 15]), follower_bounds=([0, 0], [10, 10]))
res = so.solve(sa, starts=8)
print(f"F = {res.leader_cost:.6f} at x = {res.u_leader}, y = {res.u_follower}")
assert abs(res.leader_cost - 225.0) < 1e-4

# %% [markdown]
# ## A convex nonlinear lower level: Dempe (1992)
#
# The follower's feasible set $y^2 \le x$ is convex in y for each x. The
# published solution is $(1, 1)$ with $F = 31.25$, and that is where the KKT
# formulation stops from its default start (graded `optimal`, and
# `leader_optimality == "stationary"`: a B-stationary point). It is not the
# optimum: the response is $y = \sqrt{x}$, and
# $F(x) = (x - 3.5)^2 + (\sqrt{x} + 4)^2$ has zero slope and zero curvature at
# $x = 1$ but keeps falling towards $x = 0$, where $F = 28.25$. At $(0, 0)$ the
# follower's row has no multiplier, so no KKT point is there; relaxed KKT
# points approach it with a multiplier $(3 - y)/(2y)$ that grows without
# bound, and a multistart ends within `tol` of it (*What `optimal` promises*,
# in the backends guide).

# %%
dempe = so.Bilevel(
    1, 1,
    leader_objective=lambda x, y: (x[0] - 3.5) ** 2 + (y[0] + 4) ** 2,
    follower_objective=lambda x, y: (y[0] - 3) ** 2,
    follower_constraints=lambda x, y: y[0] ** 2 - x[0],
    leader_bounds=([0], [10]))
for starts in (1, 4):
    res = so.solve(dempe, starts=starts)
    print(f"starts={starts}: F = {res.leader_cost:.8f} at x = {res.u_leader}, "
          f"y = {res.u_follower} ({res.status.value}, {res.leader_optimality} plan)")
    assert abs(res.leader_cost - (31.25 if starts == 1 else 28.25)) < 1e-4
x = np.linspace(0.0, 1.0, 5)
print("F(x, sqrt(x)) on [0, 1]:", np.round((x - 3.5) ** 2 + (np.sqrt(x) + 4) ** 2, 4))

# %% [markdown]
# ## Both backends on an equality-constrained QP lower level
#
# The follower minimizes $(y_1 - x)^2 + y_2^2 + x y_2$ subject to
# $y_1 + y_2 = x$: its response is affine in x, and `qp` substitutes it
# exactly into the leader's QP (cvxpy + Clarabel). `casadi` solves the same
# problem through the follower's KKT conditions; they agree.

# %%
eq_qp = so.Bilevel(
    1, 2,
    leader_objective=lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2 + y[1] + x[0] * y[0],
    follower_objective=lambda x, y: (y[0] - x[0]) ** 2 + y[1] ** 2 + x[0] * y[1],
    leader_constraints=lambda x, y: x[0] + y[0] - 0.2,
    follower_equalities=lambda x, y: y[0] + y[1] - x[0],
    leader_bounds=([-5], [5]))
by_qp = so.solve(eq_qp, backend="qp")
by_kkt = so.solve(eq_qp, backend="casadi")
for r in (by_qp, by_kkt):
    print(f"{r.stats.backend:7s} {r.status.value}: F = {r.leader_cost:.10f}, x = {r.u_leader}")
assert abs(by_qp.leader_cost - by_kkt.leader_cost) < 1e-7

# %% [markdown]
# ## What is refused, and why
#
# A follower that is not convex in its own decision makes the KKT conditions
# wrong (a stationary point is not a best response). The check samples the
# Hessians of the follower's functions in y at seeded points (within the
# bounds) and names the function and the point.

# %%
wavy = so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2,
                  lambda x, y: -ca.cos(3 * y[0]) + 0.5 * y[0] + 0.02 * y[0] ** 2,
                  leader_bounds=([-2], [2]), follower_bounds=([-3], [3]))
try:
    so.solve(wavy)
except so.GameError as err:
    print("GameError:", err)

# %% [markdown]
# Malformed definitions fail at construction, with a one-line message naming
# the argument.

# %%
for bad in (dict(leader_bounds=([1.0], [0.0])),
            dict(follower_equalities=lambda x, y: y[0] ** 2 - x[0])):
    try:
        so.Bilevel(1, 1, lambda x, y: x[0] + y[0], lambda x, y: y[0] ** 2, **bad)
    except so.GameError as err:
        print("GameError:", err)

# %% [markdown]
# ## The check behind "optimal"
#
# `optimal` means every residual of the shared pipeline is within `tol`: the
# follower's problem is solved again on its own at the returned x (its
# response is played only if it is optimal for the follower), and every
# constraint of both players holds at the returned (x, y).

# %%
for key, value in many.residuals.items():
    print(f"{key:26s} {value:.2e}")
print(np.round(many.u_leader, 6), np.round(many.u_follower, 6))
