# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Searching for beliefs that beat the true best response
#
# The paper's Problem 1: does the leader do best when it believes the true
# follower model $b^\star$?  `stackopt.search` looks for the belief pair
# $(b^1, b^2)$ (before and after the update at $\tau$) of least realized cost
# $J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2)$, the follower always playing its
# TRUE best response.  Continuous families are searched by multi-start
# L-BFGS-B with exact CasADi gradients; every result carries a certificate
# (the best pair re-simulated by the independent numpy path) and, in open
# loop, the exact lower bound over ALL leader plans with an update at $\tau$.
#
# Set `STACKOPT_NOTEBOOK_SMALL=1` for a quick run (fewer starts, coarser grids).

# %%
# %matplotlib inline
import os

import matplotlib.pyplot as plt
import numpy as np

import stackopt as so
from stackopt import search as S
from stackopt.problems import get

SMALL = os.environ.get("STACKOPT_NOTEBOOK_SMALL") == "1"
N_STARTS = 2 if SMALL else 8
GRID = 12 if SMALL else 41

# %% [markdown]
# ## App. B (open loop, $\tau = 3$)
#
# The paper's pair $b^1 = b^2 = b' = (8, 9)$ gives 1390.58 against 1493.94
# under $b^\star = (7, 19)$.  The diagonal family around $b^\star$ is
# $(Q^F, R^F) = (7 e^{\theta_Q}, 19 e^{\theta_R})$, one $\theta$ per belief.

# %%
app_b = get("appendix_b")
res_b = S.search(app_b.game, app_b.x0, "open_loop", 3, "diagonal", seed=0, n_starts=N_STARTS)
print(S.format_table(res_b))
paper_b = so.simulate_belief_update(app_b.game, app_b.x0, "open_loop", app_b.alternative,
                                    app_b.alternative, 3).leader_cost
print(f"paper's b' pair: {paper_b:.3f}; found: {res_b.best_cost:.3f}")


# %% [markdown]
# The leader's realized cost over the first belief's parameters (the second
# belief fixed at the best $b^2$ found), and over the second (first fixed at
# the best $b^1$).  The CasADi objective evaluates a grid point in well under
# a millisecond.

# %%
def cost_grids(problem, info, tau, res, grid):
    """J over (theta_Q, theta_R) of b1 (b2 at its best) and of b2 (b1 at its best)."""
    fam = S.DiagonalFamily(problem.game.follower)
    obj = S.Objective(S.Realized(problem.game, problem.x0, info, tau), fam)
    reach = max(4.0, float(np.max(np.abs(np.concatenate([res.theta1, res.theta2])))) + 0.5)
    axis = np.linspace(-reach, reach, grid)
    panels = []
    for which in (0, 1):
        Z = np.empty((grid, grid))
        for i, tr in enumerate(axis):
            for j, tq in enumerate(axis):
                z = np.concatenate([res.theta1, res.theta2])
                z[2 * which:2 * which + 2] = [tq, tr]
                Z[i, j] = float(obj.value(z))
        panels.append(Z)
    return axis, panels, fam


def plot_grids(problem, res, axis, panels, title):
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    base = problem.game.follower
    alt = problem.alternative
    for k, (ax, Z) in enumerate(zip(axes, panels)):
        levels = np.quantile(Z[np.isfinite(Z)], np.linspace(0, 1, 25))
        cs = ax.contourf(axis, axis, Z, levels=np.unique(levels), cmap="viridis")
        fig.colorbar(cs, ax=ax, label="realized leader cost")
        best = res.theta1 if k == 0 else res.theta2
        ax.plot(0, 0, "w*", ms=12, label="b* (truth)")
        ax.plot(np.log(alt.Q[0, 0] / base.Q[0, 0]), np.log(alt.R[0, 0] / base.R[0, 0]), "rs",
                label="paper's b'")
        ax.plot(best[0], best[1], "o", color="orange", label="best found")
        ax.set_xlabel(r"$\theta_Q = \log(Q^F / Q^{F\star})$")
        ax.set_ylabel(r"$\theta_R = \log(R^F / R^{F\star})$")
        ax.set_title(f"{title}: b{k + 1} varies")
        ax.legend(loc="lower left", fontsize=8)
    return fig


axis, panels, _ = cost_grids(app_b, "open_loop", 3, res_b, GRID)
plot_grids(app_b, res_b, axis, panels, "App. B (OL)");

# %% [markdown]
# The lower bound is the best any OL leader can do with an update at
# $\tau$ (a plan announced at 0, then the OLSE under $b^\star$); the
# inverse construction (Prop. 2) asks which belief's OLSE reproduces the
# bound's plan: with two parameters per belief it cannot, and the residual
# says by how much.

# %%
lb = res_b.lower_bound
print(f"bound {lb.value:.3f} (re-simulated {lb.resimulated:.3f}); found {res_b.best_cost:.3f};"
      f" truth {res_b.true_cost:.3f}; gap closed {100 * res_b.gap_closed:.1f} %")
print("bound plan:", np.round(lb.plan.ravel(), 3))
print(f"inverse construction: belief {S.format_cost(res_b.inverse.belief)}, "
      f"relative residual {res_b.inverse.relative_residual:.3f}")

# %% [markdown]
# ## App. C (feedback, $\tau = 3$)
#
# The paper's $b' = (29, 12)$ gives 299.43 against 347.20.  In feedback the
# realized cost has no bound in closed form; we report the best gain
# sequences found by IPOPT (best-known, not a bound) and the
# Markov-perfectness check of Def. 3.

# %%
app_c = get("appendix_c")
res_c = S.search(app_c.game, app_c.x0, "feedback", 3, "diagonal", seed=0, n_starts=N_STARTS)
print(S.format_table(res_c))
mk = res_c.markov
print(f"FSE under b*: {mk.fse_cost:.3f}; best gain sequence found: {mk.best_cost:.3f} "
      f"(x0' Q^L x0 = {float(app_c.x0 @ app_c.game.leader.Q @ app_c.x0):.3f})")
print("its gains:", np.array2string(mk.gains.K_first.ravel(), precision=3))

# %% [markdown]
# (In the grids the cost depends on $\theta_Q - \theta_R$ only: scaling
# $Q^F$ and $R^F$ together does not change a best response.  In App. C the
# best pair sits on the box bound $|\theta| \le 8$: the family's infimum
# lies at an extreme ratio $Q^F / R^F$.)
#
# The best gain sequence drives $x_1$ to zero: a huge (never played at
# $x_1 = 0$) gain at $t = 1$ makes the follower's value explode unless it
# zeroes the state, so it does so at $t = 0$.  The infimum is the constant
# $x_0^\top Q^L x_0$, approached but not attained; no belief of the family
# reproduces such gains, which is why the belief search stops well above it.

# %%
axis, panels, _ = cost_grids(app_c, "feedback", 3, res_c, GRID)
plot_grids(app_c, res_c, axis, panels, "App. C (FB)");

# %% [markdown]
# ## Collision avoidance (Sec. V)
#
# $n = 8$, $T = 20$; the true follower avoids the leader (A).  First the
# finite family of the paper's three intentions (T, I, A), all nine pairs;
# then the diagonal family around the truth.

# %%
ca_prob = get("collision_avoidance")
models = ca_prob.extras["models"]
names = list(models)
TAU_CA = 3
fin = S.search(ca_prob.game, ca_prob.x0, "open_loop", TAU_CA, "finite", models=models)
print(S.format_table(fin))
table = np.array([e.cost for e in fin.evaluations]).reshape(len(names), len(names))

fig, ax = plt.subplots(figsize=(4.5, 3.8), constrained_layout=True)
im = ax.imshow(table - fin.true_cost, cmap="coolwarm")
ax.set_xticks(range(len(names)), names)
ax.set_yticks(range(len(names)), names)
ax.set_xlabel("b2 (after the update)")
ax.set_ylabel("b1 (before)")
for i in range(len(names)):
    for j in range(len(names)):
        ax.text(j, i, f"{table[i, j] - fin.true_cost:+.2f}", ha="center", va="center",
                fontsize=8)
fig.colorbar(im, ax=ax, label="J(b1, b2) - J(b*, b*)")
ax.set_title(f"finite family, OL, tau = {TAU_CA}");

# %%
res_ca = S.search(ca_prob.game, ca_prob.x0, "open_loop", TAU_CA, "diagonal", seed=0,
                  n_starts=N_STARTS, inverse=False)
print(S.format_table(res_ca).split("\n  b1")[0])
print(f"improvement {res_ca.improvement:.4f}, bound {res_ca.lower_bound.value:.4f}, "
      f"gap closed {100 * (res_ca.gap_closed or 0):.1f} %, certificate "
      f"{res_ca.certificate.passed} ({res_ca.certificate.rel_diff:.1e})")

# %% [markdown]
# The leader cost along each parameter of $b^1$ (the others at the best pair):
# which directions of the follower model matter.

# %%
fam = S.DiagonalFamily(ca_prob.game.follower)
obj = S.Objective(S.Realized(ca_prob.game, ca_prob.x0, "open_loop", TAU_CA), fam)
best = np.concatenate([res_ca.theta1, res_ca.theta2])
steps = np.linspace(-3, 3, 9 if SMALL else 31)
fig, ax = plt.subplots(figsize=(6, 3.5), constrained_layout=True)
for k, label in enumerate(fam.names):
    vals = []
    for s in steps:
        z = best.copy()
        z[k] = best[k] + s
        vals.append(float(obj.value(z)))
    ax.plot(steps, np.array(vals) - res_ca.best_cost, label=label)
ax.set_xlabel(r"offset of one $\theta$ of $b^1$ from the best pair")
ax.set_ylabel("J - J(best)")
ax.legend(fontsize=7, ncol=2)
ax.set_title("collision avoidance, OL: cost along each belief parameter");

# %% [markdown]
# ## A strongly unstable game
#
# Scalar $A = 3$, $T = 45$, $\tau = 3$, $Q = R = 1$: re-rolling a fixed plan
# through $x_{t+1} = A x_t + \dots$ would multiply rounding by
# $3^{45} \approx 3 \cdot 10^{21}$.  The search's objective propagates every
# state by a stable closed-loop map (the OLSE forward map, the true
# follower's Riccati feedback), so the value, the gradient and the
# certificate stay accurate; the found pair never costs more than the truth.

# %%
unstable = so.LQGame(3.0, 1.0, 1.0, so.QuadraticCost(1.0, 1.0), so.QuadraticCost(1.0, 1.0), 45)
res_u = S.search(unstable, [2.0], "open_loop", 3, "diagonal", seed=0, n_starts=N_STARTS,
                 inverse=False)
print(S.format_table(res_u))
assert res_u.certificate.passed and res_u.improvement >= 0.0
