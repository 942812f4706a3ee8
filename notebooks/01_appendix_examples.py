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
# # The paper's appendix examples
#
# App. B (open loop) and App. C (feedback): a wrong belief b' gives the
# leader a lower total cost than the true follower model b*. The leader
# re-plans at the update time tau with the same belief; the follower always
# plays its true best response.

# %%
# %matplotlib inline
import numpy as np

import stackopt as so
from stackopt.plotting import plot_costs, plot_trajectory
from stackopt.problems import get

# %%
plays = {}
for name in ("appendix_b", "appendix_c"):
    prob = get(name)
    plays[name] = {
        label: so.simulate_belief_update(prob.game, prob.x0, prob.info, belief, belief, prob.tau)
        for label, belief in (("b*", None), ("b'", prob.alternative))}
    truth, wrong = plays[name]["b*"], plays[name]["b'"]
    print(f"{name} ({prob.info}, tau = {prob.tau}): J(b*) = {truth.leader_cost:.3f}, "
          f"J(b') = {wrong.leader_cost:.3f}, segments b* {np.round(truth.segment_costs, 3)}, "
          f"b' {np.round(wrong.segment_costs, 3)}")
    assert wrong.leader_cost < truth.leader_cost

# %% [markdown]
# ## App. B (open loop)
#
# The state and both players' controls; the dotted line is the update time.

# %%
plot_trajectory(plays["appendix_b"], title="App. B: open loop")

# %% [markdown]
# The leader's cost split at the update time, $J_{0:\tau-1}$ and $J_{\tau:T}$:
# the wrong belief pays more before the update and less after it.

# %%
plot_costs(plays["appendix_b"], title="App. B: leader cost by segment")

# %% [markdown]
# ## App. C (feedback)

# %%
plot_trajectory(plays["appendix_c"], title="App. C: feedback")

# %%
plot_costs(plays["appendix_c"], title="App. C: leader cost by segment")
