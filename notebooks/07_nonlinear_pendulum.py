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
# # A nonlinear game: two players on one pendulum
#
# A `NonlinearGame` takes its dynamics as a function of CasADi symbols. Here
# a pendulum (angle $p$, angular velocity $v$, time step $\Delta t$) is
# pushed by both players,
#
# $$p_{t+1} = p_t + \Delta t\, v_t, \qquad
#   v_{t+1} = v_t + \Delta t\,(-\sin p_t + u^L_t + u^F_t),$$
#
# the leader wants it at rest at $p = 0$, the follower wants it at
# $p = 0.5$. We solve it under open loop (the `casadi` backend) and under
# feedback (the `ilq` backend), then play the feedback policies from other
# initial states: they are the feedback Stackelberg policies of the game's
# LQ approximation around the returned play, so they are local: exact on the
# returned play, an approximation off it.

# %%
# %matplotlib inline
import os

import casadi as ca
import matplotlib.pyplot as plt
import numpy as np

import stackopt as so
from stackopt.plotting import plot_trajectory

SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"
DT = 0.1
T = 20 if SMALL else 40


def pendulum(x, u_leader, u_follower, t):
    return ca.vertcat(x[0] + DT * x[1],
                      x[1] + DT * (-ca.sin(x[0]) + u_leader[0] + u_follower[0]))


leader = so.PlayerModel(
    stage_cost=lambda x, u_leader, u_follower, t: x[0] ** 2 + 0.1 * x[1] ** 2 + u_leader[0] ** 2,
    terminal_cost=lambda x_T: 10 * x_T[0] ** 2 + x_T[1] ** 2)
follower = so.PlayerModel(
    stage_cost=lambda x, u_leader, u_follower, t: (x[0] - 0.5) ** 2 + 2 * u_follower[0] ** 2,
    terminal_cost=lambda x_T: 5 * (x_T[0] - 0.5) ** 2)
game = so.NonlinearGame(pendulum, n=2, m_leader=1, m_follower=1, leader=leader,
                        follower=follower, horizon=T)
x0 = np.array([2.0, 0.0])   # far from the bottom: sin p is far from p

# %% [markdown]
# ## Open loop and feedback
#
# `backend=None` picks the first backend in registry order that accepts the
# game: `casadi` under open loop (the follower's KKT conditions inside the
# leader's problem, IPOPT), `ilq` under feedback (iterated LQ to a feedback
# Stackelberg fixed point). On a nonlinear game the follower's response is
# certified only locally (`follower_optimality == "local"`): first- and
# second-order conditions, since convex costs through nonlinear dynamics need
# not make a convex problem.

# %%
ol = so.solve(game, x0, info="open_loop")
fb = so.solve(game, x0, info="feedback")
for res in (ol, fb):
    print(f"{res.stats.backend:7s} {res.status.value:8s} J^L = {res.leader_cost:.4f}  "
          f"J^F = {res.follower_cost:.4f}  follower optimality: {res.follower_optimality}")
assert ol.status.ok and fb.status.ok

# %%
plot_trajectory({"open loop": ol, "feedback": fb}, state_labels=["angle", "velocity"])

# %% [markdown]
# ## The feedback policies, off the trajectory
#
# `fb.leader_policy(t, x)` and `fb.follower_policy(t, x, u_leader)` are
# affine in the state: $u^L_t = k^L_t - K^L_t x$, and the follower, who sees
# the leader's action, $u^F_t = k^F_t - K^F_t (A_t x + B^L_t u^L) - \dots$,
# with $A_t, B^L_t$ the dynamics linearized at the returned play. Played from
# the nominal $x_0$ through the TRUE nonlinear dynamics they reproduce the
# solved play; from another initial state we compare their play with a new
# solve from that state.


# %%
def play_policies(res, start):
    """Roll the returned affine policies out through the TRUE nonlinear dynamics."""
    xs, uLs, uFs = [np.asarray(start, dtype=float)], [], []
    for t in range(T):
        uLs.append(res.leader_policy(t, xs[-1]))
        uFs.append(res.follower_policy(t, xs[-1], uLs[-1]))
        xs.append(np.asarray(pendulum(xs[-1], uLs[-1], uFs[-1], t), dtype=float).ravel())
    xs, uLs, uFs = np.array(xs), np.array(uLs), np.array(uFs)
    return xs, game.leader_cost(xs, uLs, uFs)


x_nominal, J_nominal = play_policies(fb, x0)
print(f"nominal x0: |x - fb.x| = {np.max(np.abs(x_nominal - fb.x)):.1e}, "
      f"J^L = {J_nominal:.6f} (solve: {fb.leader_cost:.6f})")
assert np.allclose(x_nominal, fb.x, atol=1e-6)

rows = []
for shift in (0.01, 0.1, 0.3, 1.0):
    start = x0 + np.array([shift, 0.0])
    x_policy, _ = play_policies(fb, start)
    again = so.solve(game, start, info="feedback")
    gap = np.max(np.abs(x_policy - again.x))
    rows.append((shift, gap))
    print(f"x0 + ({shift:4.2f}, 0): max |x(policies) - x(new solve)| = {gap:.1e} "
          f"({again.status.value})")

# %% [markdown]
# The policies reproduce the play exactly from the nominal state; from a
# shifted one their play departs from the equilibrium from there by an amount
# that grows with the shift (here roughly in proportion, a few percent of
# it): they are the equilibrium of an approximation valid near the returned
# play, not the equilibrium's feedback map. Far from the nominal play,
# re-solving from the new state is what gives the equilibrium there (an
# `LQGame`'s policies, by contrast, are exact from every state: its dynamics
# are their own linearization).

# %%
shifts, gaps = map(np.array, zip(*rows))
fig, ax = plt.subplots(figsize=(5, 3.2))
ax.loglog(shifts, gaps, "o-", label="policies vs. a new solve")
ax.loglog(shifts, gaps[-1] * shifts / shifts[-1], ":", color="grey", label="proportional")
ax.set_xlabel("shift of the initial angle")
ax.set_ylabel("max state difference")
ax.legend()
fig.tight_layout()
