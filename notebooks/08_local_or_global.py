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
# # Local or global?
#
# The `casadi` backend solves the leader's problem over the follower's KKT
# conditions with IPOPT: a local method, whose answer depends on where it
# starts. `starts=8` tries eight starting points and keeps the best plan, but
# nothing in a local answer says whether a better plan exists. The `global`
# backend (`pip install 'stackopt[global]'`, SCIP through PySCIPOpt) writes the
# follower's complementarity as SOS1 sets and proves a bound: `result.lower_bound`,
# equal to `leader_cost` within SCIP's gap (relative 1e-6) when the status is
# `optimal`. `certify=True` asks the global backend whether a local answer is
# the global one (`result.certified`).
#
# Below: the same problems through `casadi` with 1 and 8 starts and through
# `global`, and how the proved gap closes over time on the largest. With
# `STACKOPT_NOTEBOOK_SMALL=1` (the test suite) the game is shorter.

# %%
import os
import time
import warnings

import matplotlib.pyplot as plt
import numpy as np

import stackopt as so
from stackopt.games.convex import ConvexGame

warnings.simplefilter("ignore")  # LP followers: "best response is not unique" (optimistic)
SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"


def row(label, res, seconds):
    bound = res.lower_bound
    print(f"{label:<22} F = {res.leader_cost:12.6f}  bound = "
          f"{'-' if np.isnan(bound) else f'{bound:12.6f}'}  certified = {res.certified}  "
          f"({seconds:.2f} s)")


def timed(*args, **kwargs):
    start = time.perf_counter()
    res = so.solve(*args, **kwargs)
    return res, time.perf_counter() - start


# %% [markdown]
# ## A static LP-LP problem with a small good region
#
# Mersha and Dempe (2006), Example 2.1 of Dempe et al., *Bilevel Programming
# Problems* (2015): min -x - 2y s.t. 2x - 3y >= -12, x + y <= 14, y solving
# min {-y : -3x + y <= -3, 3x + y <= 30}. The follower answers
# y = min(3x - 3, 30 - 3x); the leader's rows leave x in [1, 3] (a local
# optimum F = -15 at x = 3) and x in [8, 9] (the global one, F = -20 at x = 8).

# %%
problem = so.Bilevel(
    1, 1, lambda x, y: -x[0] - 2 * y[0], lambda x, y: -y[0],
    leader_constraints=lambda x, y: [-2 * x[0] + 3 * y[0] - 12, x[0] + y[0] - 14],
    follower_constraints=lambda x, y: [-3 * x[0] + y[0] + 3, 3 * x[0] + y[0] - 30])
for label, options in (("casadi, 1 start", {}), ("casadi, starts=8", {"starts": 8}),
                       ("casadi, 1 start, cert.", {"certify": True}),
                       ("global", {"backend": "global"})):
    res, seconds = timed(problem, **options)
    row(label, res, seconds)

# %% [markdown]
# From its default start casadi stops at -15; the certificate refutes it
# (`certified = False`, with the global plan's cost in
# `stats.extra["certificate"]`). The global backend proves -20.

# %% [markdown]
# ## A random QP-LP problem
#
# A convex quadratic leader over an LP follower with two rows and the box
# 0 <= y <= 10, the leader in 0 <= x <= 10 (the problems of the test suite are
# drawn the same way).

# %%
rng = np.random.default_rng(2)
M = rng.normal(size=(3, 3))
P, p = M @ M.T / 3, rng.normal(size=3) * 3
C, c = rng.normal(size=(2, 1)), rng.normal(size=2) * 3
Gx, Gy = rng.normal(size=(2, 1)), rng.normal(size=(2, 2))
centre = rng.uniform(2, 8, 3)
g0 = -(np.hstack([Gx, Gy]) @ centre) - rng.uniform(0.5, 3, 2)


def leader(x, y):
    import casadi as ca

    z = ca.vertcat(x, y)
    return 0.5 * ca.mtimes([z.T, ca.DM(P), z]) + ca.mtimes(ca.DM(p).T, z)


qp_lp = so.Bilevel(
    1, 2, leader, lambda x, y: sum((C[i, 0] * x[0] + c[i]) * y[i] for i in range(2)),
    follower_constraints=lambda x, y: [Gx[i, 0] * x[0] + Gy[i, 0] * y[0] + Gy[i, 1] * y[1]
                                       + g0[i] for i in range(2)],
    leader_bounds=([0], [10]), follower_bounds=([0, 0], [10, 10]))
for label, options in (("casadi, 1 start", {}), ("casadi, starts=8", {"starts": 8}),
                       ("casadi, 8 st., cert.", {"starts": 8, "certify": True}),
                       ("global", {"backend": "global"})):
    res, seconds = timed(qp_lp, **options)
    row(label, res, seconds)

# %% [markdown]
# ## An open-loop game with a bounded follower
#
# An LQ game (n = 2, spectral radius 1.2) whose follower's input is limited
# to |u| <= 0.3: over T stages the follower has 2T complementarity pairs (its
# box rows), and the leader's problem is non-convex in the follower's active
# set.


# %%
def bounded_game(T, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(2, 2))
    A *= 1.2 / max(abs(np.linalg.eigvals(A)))
    lq = so.LQGame(A=A, B_leader=rng.normal(size=(2, 1)), B_follower=rng.normal(size=(2, 1)),
                   leader=so.QuadraticCost(np.eye(2), np.eye(1)),
                   follower=so.QuadraticCost(2 * np.eye(2), np.eye(1)), horizon=T)
    return ConvexGame.from_lq(lq, follower=dict(u_lower=[-0.3], u_upper=[0.3])), \
        np.array([3.0, -2.0])


T = 6 if SMALL else 12
game, x0 = bounded_game(T)
for label, options in (("casadi, 1 start", {}), ("casadi, starts=8", {"starts": 8}),
                       ("casadi, 1 start, cert.", {"certify": True}),
                       ("global", {"backend": "global"})):
    res, seconds = timed(game, x0, **options)
    row(label, res, seconds)
print("follower pairs:", res.stats.extra["pairs"], " SCIP nodes:", res.stats.extra["nodes"])

# %% [markdown]
# ## The gap over time
#
# A solve stopped early (`time_limit=` seconds, or `max_iter=` SCIP nodes,
# which unlike a time limit does not depend on the machine's load) has status
# `user_limit`, the bound reached in `lower_bound`, and the best plan found so
# far, if any, in `stats.extra["incumbent_leader_cost"]`. Stopped at a series
# of node limits, the game above shows the bound rising to the optimum and
# the best plan appearing (each point at SCIP's own time for that many nodes).

# %%
final = so.solve(game, x0, backend="global")
optimum = final.leader_cost
seconds, below, above = [], [], []
for nodes in (1, 2, 4, 8, 12, 16, 20, 24):
    res = so.solve(game, x0, backend="global", max_iter=nodes)
    extra = res.stats.extra
    seconds.append(extra["scip_time"])
    below.append(optimum - res.lower_bound)
    above.append(extra.get("incumbent_leader_cost", res.leader_cost) - optimum)
    print(f"{nodes:3d} nodes  {res.status.value:<10} bound = {res.lower_bound:.8f}  best = "
          f"{extra.get('incumbent_leader_cost', res.leader_cost):.8f}")
fig, ax = plt.subplots(figsize=(6, 3.5))
floor = 1e-10
ax.semilogy(seconds, np.maximum(below, floor), "o-", label="optimum - proved bound")
ax.semilogy(seconds, np.maximum(above, floor), "s--", label="best plan found - optimum")
ax.axhline(1e-6 * abs(optimum), ls=":", c="gray", label="SCIP's gap limit (relative 1e-6)")
ax.set_xlabel("SCIP time (s)")
ax.set_ylabel("distance to the optimum")
ax.set_title(f"global backend, bounded follower, T = {T} ({2 * T} pairs)")
ax.legend(fontsize=8)
fig.tight_layout()
print(f"optimal: F = {final.leader_cost:.8f}, bound = {final.lower_bound:.8f}, "
      f"{final.stats.extra['nodes']} nodes")

# %% [markdown]
# A local answer costs a fraction of a second and is often the global one;
# only the global backend can say so, and the proof takes longer as the
# follower's complementarity pairs grow (see `benchmarks/bench_bilevel.py
# --global`). `solve(..., starts=8, certify=True)` combines the two: the
# local answer, and whether it is global.
