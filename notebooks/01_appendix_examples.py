# %% [markdown]
# # The paper's appendix examples
#
# App. B (open loop) and App. C (feedback): a wrong belief b' gives the
# leader a lower total cost than the true follower model b*.

# %%
import numpy as np

import stackopt as so
from stackopt.problems import get

# %%
for name in ("appendix_b", "appendix_c"):
    prob = get(name)
    truth = so.simulate_belief_update(prob.game, prob.x0, prob.info, None, None, prob.tau)
    wrong = so.simulate_belief_update(prob.game, prob.x0, prob.info, prob.alternative,
                                      prob.alternative, prob.tau)
    print(f"{name}: J(b*) = {truth.leader_cost:.3f}, J(b') = {wrong.leader_cost:.3f}, "
          f"segments b* {np.round(truth.segment_costs, 3)}, b' {np.round(wrong.segment_costs, 3)}")

# %%
import matplotlib.pyplot as plt

prob = get("appendix_b")
fig, ax = plt.subplots(figsize=(5, 3))
for label, belief in (("b*", None), ("b'", prob.alternative)):
    sim = so.simulate_belief_update(prob.game, prob.x0, "open_loop", belief, belief, prob.tau)
    ax.plot(sim.x[:, 0], marker="o", label=label)
ax.axvline(prob.tau, color="gray", ls=":")
ax.set_xlabel("t")
ax.set_ylabel("x_t")
ax.legend()
