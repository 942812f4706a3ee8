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
# # The paper's Monte Carlo study (Sec. V), step by step
#
# A leader and a follower, two double integrators with references, play a
# Stackelberg game over T = 20 steps. The follower has one of three intentions:
# tracking the leader (T), indifferent (I) or avoiding (A). The leader re-plans
# every tau steps under a belief: one of the three fixed models, or the current
# argmax of a multiple-model adaptive estimator (Ad). For each run (x0, sigma)
# and each truth x policy x tau x information structure we record the leader's
# total cost, then ask how often each belief has the lowest cost (Figs. 2-5) and
# by how much each exceeds the run's minimum on average (Fig. 6).
#
# With `STACKOPT_NOTEBOOK_SMALL=1` (the test suite) the sweep has 40 runs
# instead of the paper's 1000.

# %%
# %matplotlib inline
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from stackopt import montecarlo as mc
from stackopt import plotting
from stackopt.estimation import MMAE
from stackopt.problems import collision_avoidance as ca
from stackopt.simulate import simulate_periodic
from stackopt.cli.reproduce import reproduce

SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"
RUNS = 40 if SMALL else 1000

# %% [markdown]
# ## 1. The game (Sec. V-A)
# State x = [x^L, x^F, r^L, r^F] in R^8; A = blkdiag(D, D, sigma I, sigma I).
# The paper gives the cost matrices by block pattern and sign only; the values
# are documented in `problems/collision_avoidance.py`. Every one is PSD:

# %%
A, B_leader, B_follower = ca.dynamics(0.5)
print("A(sigma = 0.5) =\n", A)
print("B^L =", B_leader.ravel(), " B^F =", B_follower.ravel())
costs = {"leader": ca.leader_cost(), **{f"follower {k}": v for k, v in
                                        ca.follower_models().items()}}
for name, cost in costs.items():
    print(f"{name:>11}: min eigenvalue of Q = {np.linalg.eigvalsh(cost.Q).min():+.2e}, "
          f"R = {cost.R.ravel()}")

# %% [markdown]
# ## 2. One run, played out
# Run 0 of the study: its (sigma, x0) come from `default_rng([seed, 0])`, so
# they are the same whatever else is computed. The follower is avoiding (A);
# the leader re-plans every step (tau = 1) under open loop.

# %%
config = mc.StudyConfig(runs=RUNS)
sigma, x0 = mc.sample_run(config, 0)
game = ca.game(sigma, "A", config.horizon)
models = ca.follower_models()
print(f"sigma = {sigma:.3f}, x0 = {np.round(x0, 2)}")
plays = {}
for name in mc.POLICIES:
    policy = MMAE(models, config.temperature) if name == "Ad" else models[name]
    plays[name] = simulate_periodic(game, x0, "open_loop", 1, policy)
    print(f"policy {name:>2}: leader cost {plays[name].leader_cost:.4f}")

# %% [markdown]
# The estimator's model probabilities along the run (row 0 is the uniform
# prior) and the belief it hands the leader at each re-plan:

# %%
import matplotlib.pyplot as plt

ad = plays["Ad"]
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.2), layout="constrained")
for j, name in enumerate(ad.model_names):
    ax1.plot(ad.probabilities[:, j], marker=".", label=f"P({name})")
ax1.set_xlabel("t")
ax1.set_ylabel("model probability")
ax1.legend()
for name, play in plays.items():
    ax2.plot(play.x[:, 0] - play.x[:, 2], label=name)
ax2.set_xlabel("t")
ax2.set_ylabel("p^L - p^F")
ax2.legend(title="policy")
print("beliefs at the re-plans:", "".join(ad.belief_names))

# %% [markdown]
# ## 3. The fast kernel against the straightforward one
# `compute_chunk` batches the study over runs (maps computed once per sigma,
# model and time-to-go); `compute_chunk_naive` re-solves every re-plan from
# scratch with `simulate_periodic`. Both are handed the game as a
# `StudyProblem` (the kernel module never imports a problem definition);
# `reproduce` uses this one by default. They agree to rounding:

# %%
problem = ca.study_problem()
fast = mc.compute_chunk(config, [0], problem)
naive = mc.compute_chunk_naive(config, [0], problem)
rel = np.max(np.abs(fast.leader_cost - naive.leader_cost) / np.abs(naive.leader_cost))
print(f"largest relative difference over {fast.leader_cost.size} cells: {rel:.1e}")
assert rel < 1e-9

# %% [markdown]
# ## 4. The sweep
# `reproduce` is the Python side of `stackopt reproduce`: chunks of runs are
# written as they complete (re-running resumes), then runs.csv, summary.json,
# problem.json, the figures and report.md.

# %%
out = Path(tempfile.mkdtemp()) / "sweep"
summary = reproduce(out, runs=RUNS, progress=False)
print(summary["sweep"])
print(sorted(p.name for p in out.iterdir()))

# %% [markdown]
# ## 5. Figs. 2 and 4: % of runs in which each belief has the lowest cost (tau = 1)

# %%
plotting.lowest_cost_matrix(summary, "open_loop")

# %%
plotting.lowest_cost_matrix(summary, "feedback")

# %% [markdown]
# ## 6. Figs. 3 and 5: the same over the re-planning period tau
# Under OL the true belief is beaten more often the more often the leader
# re-plans (at tau = T it is optimal, the OLSE optimality condition); under FB
# the fixed beliefs do not depend on tau at all (the FSE is time-consistent).

# %%
plotting.update_time_bars(summary, "open_loop", list(mc.TRUTHS))

# %%
plotting.update_time_bars(summary, "feedback", list(mc.TRUTHS))

# %% [markdown]
# ## 7. Fig. 6: mean % above the run's minimum cost

# %%
plotting.excess_cost_matrices(summary)

# %% [markdown]
# ## 8. The claims of Sec. V-D, checked

# %%
for claim in summary["claims"]:
    print(f"[{'holds' if claim['holds'] else 'does not hold'}] {claim['claim']}\n"
          f"    {claim['evidence']}")

# %%
print(json.dumps(summary["open_loop"]["lowest_cost_share"], indent=1))
