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
# # Receding-horizon control: re-plan a window at every step
#
# A leader that acts for longer than one plan re-plans as it goes: at every
# step it solves the game over the next $H$ stages from the state it is in,
# commits to that plan (open loop: the controls; feedback: the policies),
# applies the first control and starts again one step later.
# `stackopt.RecedingHorizon` does this, warm-starting every re-plan from the
# previous plan shifted by one stage.
#
# The follower here is simulated: at each step it plays its TRUE best
# response to the plan the leader committed to (the play of `leader.last`,
# realized against the game's follower), and the state moves one step. The
# leader never sees the true follower: it plans against its belief, here the
# estimate of an MMAE over the three intentions of Sec. V, which observes
# each state it is given.

# %%
# %matplotlib inline
import os
import warnings

import matplotlib.pyplot as plt
import numpy as np
from stackopt.problems import collision_avoidance as lq_problem
from stackopt.problems import collision_unicycle as cu

import stackopt as so

SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"


def closed_loop(leader, x0, steps):
    """Play ``steps`` steps: the leader's first control, the TRUE follower's response."""
    xs, beliefs = [x0], []
    for _ in range(steps):
        leader.step(xs[-1])
        xs.append(leader.last.x[1])   # the state the committed plan's true play reaches
        beliefs.append(getattr(leader.estimator, "belief", "fixed"))
    return np.array(xs), beliefs


def timing(leader):
    """Median and p90 of the time per step."""
    ms = 1e3 * np.array(leader.timings[1:])   # the first re-plan is cold in every run
    return f"median {np.median(ms):.1f} ms, p90 {np.quantile(ms, 0.9):.1f} ms"


# %% [markdown]
# ## An LQ game: the collision-avoidance game of Sec. V
#
# Two double integrators; the follower is truly avoiding (A). The leader
# re-plans a feedback window of $H = 10$ stages at every step against the
# MMAE's current estimate.

# %%
game = lq_problem.game(sigma=0.9, truth="A")
x0 = np.array([2.0, 0.0, 1.0, 0.0, -3.0, 0.0, 3.0, 0.0])
estimator = so.MMAE(lq_problem.follower_models())
leader = so.RecedingHorizon(game, "feedback", horizon=10, belief=estimator)
xs, beliefs = closed_loop(leader, x0, 30)
print("beliefs:", "".join(beliefs))
print("time per step:", timing(leader))
print("statuses:", {s.value for s in leader.statuses})

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.5))
ax1.plot(xs[:, 0], label="leader position")
ax1.plot(xs[:, 2], label="follower position")
ax1.set_xlabel("t")
ax1.legend()
for name, p in zip(estimator.names, estimator.history.T):
    ax2.plot(p, label=f"P({name})")
ax2.set_xlabel("t")
ax2.legend()
plt.tight_layout()

# %% [markdown]
# ## A nonlinear game: two unicycles
#
# The same scenario with unicycle agents (`collision_unicycle`, $n = 12$),
# feedback information, the `ilq` backend, a window of $H = 20$ stages.
# The same closed loop runs twice: warm (each re-plan from the previous
# plan shifted, the default) and cold (`shift=False`); both reach the same
# states, the warm one in fewer iterations.

# %%
H, steps = (10, 8) if SMALL else (20, 25)
game = cu.game("A", H)
x0 = cu.random_x0(np.random.default_rng(3))
runs = {}
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for shift in (True, False):
        leader = so.RecedingHorizon(game, "feedback", horizon=H, shift=shift, backend="ilq")
        runs["warm" if shift else "cold"] = (leader, closed_loop(leader, x0, steps)[0])
for name, (leader, xs) in runs.items():
    print(f"{name}: {timing(leader)}, iterations {leader.iterations}")
print("largest state difference, warm vs cold:",
      f"{np.max(np.abs(runs['warm'][1] - runs['cold'][1])):.1e}")

# %%
xs = runs["warm"][1]
fig, ax = plt.subplots(figsize=(5, 5))
ax.plot(xs[:, 0], xs[:, 1], "o-", ms=3, label="leader")
ax.plot(xs[:, 4], xs[:, 5], "o-", ms=3, label="follower")
ax.plot(*x0[cu.G_L], "k*", ms=12, label="leader's goal")
ax.plot(*x0[cu.G_F], "kx", ms=10, label="follower's goal")
ax.set_aspect("equal")
ax.legend()
