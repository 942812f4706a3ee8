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
# # Two followers: believing a wrong intention for one driver
#
# The collision-avoidance scenario of Sec. V with two human drivers
# (`stackopt.problems.collision_two_drivers`): an autonomous leader and two
# drivers on a line, each a double integrator tracking a decaying reference
# (12 states). Each driver has an intention towards the leader, tracking (T),
# indifferent (I) or avoiding (A), and a mild wish to stay apart from the
# other driver, which couples them: given the leader's announced strategy the
# drivers play a Nash equilibrium among themselves (open loop: over whole
# control sequences; feedback: stage by stage, seeing $x_t$ and $u^L_t$).
#
# The leader does not know the intentions. It plans against a *belief pair*
# (one model per driver); the realized play is always the Nash equilibrium of
# the TRUE drivers. Here both drivers truly avoid, (A, A), and the leader may
# believe any of the nine pairs. Question: does a wrong belief ever lower the
# leader's realized cost?

# %%
import os
import warnings

import matplotlib.pyplot as plt
import numpy as np
from stackopt.problems import collision_two_drivers as c2

import stackopt as so
from stackopt.plotting import plot_costs, plot_trajectory
from stackopt.search import search

warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"
DRAWS = 12 if SMALL else 40
TRUTH = ("A", "A")
PAIRS = c2.belief_pairs()

# %% [markdown]
# ## One solve per belief pair
#
# `belief` is a sequence with one model per follower (`c2.beliefs(pair)`
# builds it; `None` would mean that driver's truth). The leader's cost is
# realized against the true drivers; `follower_cost` is a list, one cost per
# driver.

# %%
prob = c2.problem(sigma=0.5, truth=TRUTH)
for info in ("open_loop", "feedback"):
    res = so.solve(prob.game, prob.x0, info=info)
    print(f"{info:9s}: J^L = {res.leader_cost:.3f}, drivers' costs "
          f"{[round(c, 3) for c in res.follower_cost]}, status {res.status.value}")

# %% [markdown]
# ## Monte Carlo over random initial states and reference decays
#
# As in Sec. V: $x_0$ uniform on $[-20, 20]^{12}$, $\sigma$ uniform on
# $(0, 1]$. For every draw the leader solves with each of the nine belief
# pairs, held fixed over the whole horizon, under both information
# structures; we record the realized cost relative to believing the truth.

# %%
rng = np.random.default_rng(2026)
excess = {info: np.empty((DRAWS, len(PAIRS))) for info in ("open_loop", "feedback")}
draws = []
for d in range(DRAWS):
    sigma = 1.0 - rng.uniform(0.0, 1.0)          # in (0, 1]
    x0 = rng.uniform(-20.0, 20.0, 12)
    game = c2.game(sigma, TRUTH)
    draws.append((sigma, x0))
    for info in excess:
        costs = [so.solve(game, x0, info=info, belief=c2.beliefs(p)).leader_cost
                 for p in PAIRS]
        truth = costs[PAIRS.index(TRUTH)]
        excess[info][d] = (np.array(costs) - truth) / truth

truth_column = PAIRS.index(TRUTH)
for info, rel in excess.items():
    wrong = np.delete(rel, truth_column, axis=1)
    wins = wrong.min(axis=1) < -1e-9
    print(f"{info:9s}: a wrong pair beats the truth in {wins.sum()} of {DRAWS} draws "
          f"(largest gain {max(0.0, -100 * wrong.min()):.4f}%); wrong pairs cost "
          f"{100 * np.median(wrong):.2f}% more in the median, {100 * wrong.max():.1f}% at most")

# %% [markdown]
# Open loop with a fixed belief never beats the truth, and it cannot: the
# open-loop Stackelberg plan under the true drivers minimizes the leader's
# cost over ALL plans given the true drivers' Nash response, which is exactly
# what is realized. Under feedback the leader's gains are not optimal over
# all gain sequences (the FSE is stage-wise, not a global optimum of the
# realized cost), so a wrong model can happen to do better: in some draws it
# does, mostly by believing one driver indifferent (I) or tracking (T) while
# the other is right. Which pairs win:

# %%
fb = excess["feedback"]
for d in np.flatnonzero(fb.min(axis=1) < -1e-9):
    best = int(np.argmin(fb[d]))
    print(f"draw {d:2d}: sigma = {draws[d][0]:.2f}, best belief {PAIRS[best]}, "
          f"gain {-100 * fb[d, best]:.4f}%")

# %% [markdown]
# ## Open loop with a belief switch
#
# In open loop a wrong belief can only win if the leader re-plans: a wrong
# pair on $[0, \tau)$, then the truth from $\tau$ on
# (`simulate_belief_update(game, x0, "open_loop", b1, None, tau)`; with two
# followers `tau` may also be one update time per driver). The plan announced
# at 0 shapes the drivers' response over the whole horizon, and the leader
# later abandons it: believing a wrong intention at first can be cheaper than
# announcing the true OLSE and re-planning it.

# %%
TAU = 1
switch = np.empty((DRAWS, len(PAIRS)))
for d, (sigma, x0) in enumerate(draws):
    game = c2.game(sigma, TRUTH)
    truth = so.simulate_belief_update(game, x0, "open_loop", None, None, TAU).leader_cost
    switch[d] = [(so.simulate_belief_update(game, x0, "open_loop", c2.beliefs(p), None,
                                            TAU).leader_cost - truth) / truth for p in PAIRS]
wins = switch.min(axis=1) < -1e-9
print(f"open loop, wrong pair on [0, {TAU}) then the truth: beats the truth in {wins.sum()} of "
      f"{DRAWS} draws; largest gain {-100 * switch.min():.4f}%")

# %% [markdown]
# The lower bound of `stackopt.search` tells how much ANY open-loop strategy
# with an update at $\tau$ could gain (a plan announced at 0, the OLSE
# against the true drivers from $x_\tau$); the search over all 81 pairs of
# belief pairs finds the best and certifies it by an independent second path.

# %%
d = int(np.argmin(switch.min(axis=1)))
sigma, x0 = draws[d]
game = c2.game(sigma, TRUTH)
found = search(game, x0, "open_loop", TAU, "finite",
                models=[c2.driver_models(1), c2.driver_models(2)])
print(f"draw {d}: truth {found.true_cost:.4f}, best pair {found.belief_names} "
      f"{found.best_cost:.4f}, lower bound {found.lower_bound.value:.4f}, "
      f"certificate relative difference {found.certificate.rel_diff:.1e}")

# %% [markdown]
# ## Learning the intentions: the joint estimator
#
# With `simulate_periodic(..., "adaptive", models=[models_1, models_2])` the
# leader re-plans every step with the most probable pair of a
# `stackopt.JointMMAE`: one probability per combination of intentions (nine
# here), each predicting the state with the drivers' Nash response of that
# combination. Joint, not one estimator per driver, because the drivers'
# Nash equilibrium couples them: what driver 1 does depends on what driver 2
# is. The uniform prior ties and picks the first pair, (T, T); below the
# drivers are (A, I).

# %%
learning = c2.game(0.5, ("A", "I"))
adaptive = so.simulate_periodic(learning, prob.x0, "feedback", 1, "adaptive",
                                models=[c2.driver_models(1), c2.driver_models(2)])
informed = so.simulate_periodic(learning, prob.x0, "feedback", 1, None)
print("beliefs:", " ".join(adaptive.belief_names[:6]), "...")
print(f"J^L adaptive {adaptive.leader_cost:.3f}, knowing the truth {informed.leader_cost:.3f}")
last = dict(zip(adaptive.model_names, adaptive.probabilities[-1]))
print("final P(A,I) =", round(last["A,I"], 3), "; driver 1's marginal over T, I, A:",
      np.round(np.sum(adaptive.probabilities[-1].reshape(3, 3), axis=1), 3))
# Per-follower update times: the leader learns driver 1 at t = 2 and driver 2 at t = 6.
late = so.simulate_belief_update(learning, prob.x0, "feedback", c2.beliefs(("T", "T")), None,
                                 tau=[2, 6])
print(f"learned at 2 and 6: re-plans at {late.update_times.tolist()}, J^L {late.leader_cost:.3f}")

# %% [markdown]
# The first step, planned against (T, T), already separates the hypotheses
# and the belief is (A, I) from then on; the probabilities stay spread
# (later steps, with the states near their references, carry little
# evidence), which does not matter here since the argmax is right.

# %% [markdown]
# ## Figures
#
# The realized cost of every belief pair relative to the truth, per draw
# (below zero: the wrong belief wins; a symmetric log scale, linear within
# 0.001%), then the best OL switch of the draw above against the truth, by
# segment, and its trajectories.

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
for ax, (label, rel) in zip(axes, (("open loop, fixed", excess["open_loop"]),
                                   ("feedback, fixed", excess["feedback"]),
                                   (f"open loop, switch at tau = {TAU}", switch))):
    for k, pair in enumerate(PAIRS):
        ax.plot(np.full(DRAWS, k), 100 * rel[:, k], ".", alpha=0.6)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(range(len(PAIRS)), ["".join(p) for p in PAIRS])
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_title(label)
    ax.set_xlabel("believed (driver 1, driver 2)")
    ax.set_ylabel("excess leader cost, %")
    ax.grid(alpha=0.3)
best = PAIRS[int(np.argmin(switch[d]))]
runs = {"truth": so.simulate_belief_update(game, x0, "open_loop", None, None, TAU),
        "".join(best): so.simulate_belief_update(game, x0, "open_loop", c2.beliefs(best),
                                                 None, TAU)}
fig.tight_layout()
plot_costs(runs, title=f"draw {d}: OL, switch to the truth at tau = {TAU}")
plot_trajectory(runs, states=[0, 2, 4], state_labels=c2.STATE_NAMES,
                title="positions of the leader and the two drivers")

# %% [markdown]
# ## Discussion
#
# (Counts below are from the full run of 40 draws; the test suite runs 12.)
#
# * Holding a belief over the whole horizon, open loop is immune: the truth
#   is optimal for the leader by construction, with two followers as with
#   one. Every wrong pair costs more (in the median a fraction of a percent,
#   at worst about 15%).
# * Under feedback a wrong intention for one driver lowers the leader's cost
#   in a minority of draws (4 of these 40; the lead measured about 8 of 40
#   on another set of draws), because the FSE is not the leader's best gain
#   sequence against the true drivers. The gains are small: at most about
#   0.3% of the cost, usually far less. The winning pairs keep one driver
#   right and believe the other indifferent or tracking.
# * In open loop a switch to the truth at $\tau = 1$ after a wrong first
#   belief wins more often (18 of 40 draws) but by even less (below 0.1%),
#   far from the lower bound (about 2.5% below the truth on the draw
#   searched): the nine belief pairs are a coarse family, and the bound says
#   how much room a richer family, or a plan designed directly, would have.
# * None of this makes self-deception a strategy: the winning pair changes
#   from draw to draw, and finding it needs the truth.
