"""Published static bilevel problems with a convex lower level, and their best-known values.

Each entry names its original source; the data and the best-known leader
objective F* are as collected in BASBLib (Paulavicius, Kleniati and Adjiman,
the "Branch-And-Sandwich BiLevel solver" test library: labels such as
``lh_1994_01`` are its names), which records the original papers.  Bounds on
``y`` are the follower's own constraints (they enter its KKT conditions);
bounds on ``x`` are the leader's.  Classes: ``LP`` (linear lower level),
``QP`` (convex quadratic lower level) and ``NLP`` (convex nonlinear lower
level or constraints).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import stackopt as so

INF = float("inf")


@dataclass(frozen=True)
class Published:
    """A published problem: its name, class, source, builder and best-known F*."""

    name: str
    kind: str
    source: str
    build: Callable[[], so.Bilevel]
    best: float


def _lp_problems() -> list[Published]:
    return [
        # Clark & Westerberg (1988), Naval Res. Logist. 35, 413-418.
        Published("cw_1988_01", "LP", "Clark & Westerberg 1988", lambda: so.Bilevel(
            1, 1, lambda x, y: x[0] - 4 * y[0], lambda x, y: y[0],
            follower_constraints=lambda x, y: [-2 * x[0] + y[0], 2 * x[0] + 5 * y[0] - 108,
                                               2 * x[0] - 3 * y[0] + 4],
            leader_bounds=([0], [30]), follower_bounds=([0], [30])), -37.0),
        # Liu & Hart (1994), EJOR 73, 164-166.
        Published("lh_1994_01", "LP", "Liu & Hart 1994", lambda: so.Bilevel(
            1, 1, lambda x, y: -x[0] - 3 * y[0], lambda x, y: y[0],
            follower_constraints=lambda x, y: [-x[0] + y[0] - 3, x[0] + 2 * y[0] - 12,
                                               4 * x[0] - y[0] - 12],
            leader_bounds=([0], [INF]), follower_bounds=([0], [INF])), -16.0),
        # Bard (1991), JOTA 68, 371-378 (the version of Shimizu, Ishizuka & Bard 1997).
        Published("sib_1997_02v", "LP", "Shimizu, Ishizuka & Bard 1997", lambda: so.Bilevel(
            1, 1, lambda x, y: x[0] - 4 * y[0], lambda x, y: y[0],
            follower_constraints=lambda x, y: [-x[0] - y[0] + 3, -2 * x[0] + y[0],
                                               2 * x[0] + y[0] - 12, 3 * x[0] - 2 * y[0] - 4],
            leader_bounds=([0], [10]), follower_bounds=([0], [10])), -12.0),
        # Bard (1984), Naval Res. Logist. Q. 31, 13-26, Example 1.
        Published("b_1984_01", "LP", "Bard 1984", lambda: so.Bilevel(
            1, 1, lambda x, y: x[0] + y[0], lambda x, y: -5 * x[0] - y[0],
            follower_constraints=lambda x, y: [-x[0] - 0.5 * y[0] + 2, -0.25 * x[0] + y[0] - 2,
                                               x[0] + 0.5 * y[0] - 8, x[0] - 2 * y[0] - 2],
            leader_bounds=([0], [10]), follower_bounds=([0], [10])), 28 / 9),
        # Anandalingam & White (1990), IEEE TAC 35, 1170-1173.
        Published("aw_1990_01", "LP", "Anandalingam & White 1990", lambda: so.Bilevel(
            1, 1, lambda x, y: -x[0] - 3 * y[0], lambda x, y: -x[0] + 3 * y[0],
            follower_constraints=lambda x, y: [-x[0] - 2 * y[0] + 10, x[0] - 2 * y[0] - 6,
                                               2 * x[0] - y[0] - 21, x[0] + 2 * y[0] - 38,
                                               -x[0] + 2 * y[0] - 18],
            leader_bounds=([0], [50]), follower_bounds=([0], [50])), -49.0),
        # Bard (1991), JOTA 68, Example 2.2: two optimal solutions.
        Published("b_1991_01", "LP", "Bard 1991", lambda: so.Bilevel(
            1, 2, lambda x, y: -x[0] + 10 * y[0] - y[1], lambda x, y: -y[0] - y[1],
            follower_constraints=lambda x, y: [x[0] + y[0] - 1, x[0] + y[1] - 1,
                                               y[0] + y[1] - 1],
            leader_bounds=([0], [10]), follower_bounds=([0, 0], [10, 10])), -1.0),
        # Clark & Westerberg (1990), Comput. Chem. Eng. 14, 87-97, Sect. 3.1.
        Published("cw_1990_01", "LP", "Clark & Westerberg 1990", lambda: so.Bilevel(
            1, 2, lambda x, y: -x[0] - 3 * y[0] + 2 * y[1], lambda x, y: -y[0],
            follower_constraints=lambda x, y: [-2 * x[0] + y[0] + 4 * y[1] - 16,
                                               8 * x[0] + 3 * y[0] - 2 * y[1] - 48,
                                               -2 * x[0] + y[0] - 3 * y[1] + 12],
            leader_bounds=([0], [8]), follower_bounds=([0, 0], [4, 4])), -13.0),
        # Bard & Falk (1982), Comput. Oper. Res. 9, 77-100, Example 2.
        Published("bf_1982_02", "LP", "Bard & Falk 1982", lambda: so.Bilevel(
            2, 2, lambda x, y: -2 * x[0] + x[1] + 0.5 * y[0],
            lambda x, y: x[0] + x[1] - 4 * y[0] + y[1],
            follower_constraints=lambda x, y: [-2 * x[0] + y[0] - y[1] + 2.5,
                                               x[0] - 3 * x[1] + y[1] - 2, x[0] + x[1] - 2],
            leader_bounds=([0, 0], [10, 10]), follower_bounds=([0, 0], [10, 10])), -3.25),
        # Bard & Falk (1982), Example 1.
        Published("bf_1982_01", "LP", "Bard & Falk 1982", lambda: so.Bilevel(
            2, 3, lambda x, y: -8 * x[0] - 4 * x[1] + 4 * y[0] - 40 * y[1] + 4 * y[2],
            lambda x, y: x[0] + 2 * x[1] + y[0] + y[1] + 2 * y[2],
            follower_constraints=lambda x, y: [-y[0] + y[1] + y[2] - 1,
                                               2 * x[0] - y[0] + 2 * y[1] - 0.5 * y[2] - 1,
                                               2 * x[1] + 2 * y[0] - y[1] - 0.5 * y[2] - 1],
            leader_bounds=([0, 0], [10, 10]), follower_bounds=([0] * 3, [10] * 3)), -26.0),
        # Savard (1989), PhD thesis, Ecole Polytechnique de Montreal: a leader
        # constraint that involves the follower's decision.
        Published("s_1989_01", "LP", "Savard 1989", lambda: so.Bilevel(
            2, 3, lambda x, y: -8 * x[0] - 4 * x[1] + 4 * y[0] - 40 * y[1] + 4 * y[2],
            lambda x, y: 2 * y[0] + y[1] + 2 * y[2],
            leader_constraints=lambda x, y: x[0] + 2 * x[1] - y[2] - 1.3,
            follower_constraints=lambda x, y: [-y[0] + y[1] + y[2] - 1,
                                               4 * x[0] - 2 * y[0] + 4 * y[1] - y[2] - 2,
                                               4 * x[1] + 4 * y[0] - 2 * y[1] - y[2] - 2],
            leader_bounds=([0, 0], [10, 10]), follower_bounds=([0] * 3, [10] * 3)), -14.6),
        # Candler & Townsley (1982), Comput. Oper. Res. 9, 59-76, Sect. 6: slack
        # variables make the follower's rows equalities.
        Published("ct_1982_01", "LP", "Candler & Townsley 1982", lambda: so.Bilevel(
            2, 6, lambda x, y: -8 * x[0] - 4 * x[1] + 4 * y[0] - 40 * y[1] - 4 * y[2],
            lambda x, y: x[0] + 2 * x[1] + y[0] + y[1] + 2 * y[2],
            follower_equalities=lambda x, y: [
                -y[0] + y[1] + y[2] + y[3] - 1,
                2 * x[0] - y[0] + 2 * y[1] - 0.5 * y[2] + y[4] - 1,
                2 * x[1] + 2 * y[0] - y[1] - 0.5 * y[2] + y[5] - 1],
            leader_bounds=([0, 0], [10, 10]), follower_bounds=([0] * 6, [10] * 6)), -29.2),
    ]


def _qp_problems() -> list[Published]:
    return [
        # Bard (1991), JOTA 68, Example 2.1 (Bard 1998, Example 8.1.1): a follower
        # objective bilinear in (x, y), linear in y.
        Published("b_1991_02", "LP", "Bard 1991", lambda: so.Bilevel(
            1, 2, lambda x, y: x[0] + y[1], lambda x, y: 2 * y[0] + x[0] * y[1],
            follower_constraints=lambda x, y: x[0] - y[0] - y[1] + 4,
            leader_bounds=([2], [4]), follower_bounds=([0, 0], [10, 10])), 2.0),
        # Yezza (1996), JOTA 89, 189-219, Example 3.1: the follower is indifferent at
        # the optimum (optimistic convention).
        Published("y_1996_02", "LP", "Yezza 1996", lambda: so.Bilevel(
            1, 1, lambda x, y: -(4 * x[0] - 3) * y[0] + 2 * x[0] + 1,
            lambda x, y: -(1 - 4 * x[0]) * y[0] - 2 * x[0] - 2,
            leader_bounds=([0], [1]), follower_bounds=([0], [1])), 1.5),
        # Dempe (2000), Comput. Optim. Appl. 15, 145-166, Example 5.6 (d = 1).
        Published("d_2000_01", "LP", "Dempe 2000", lambda: so.Bilevel(
            1, 1, lambda x, y: (-x[0] + y[0] + 1) ** 2, lambda x, y: x[0] * y[0],
            follower_constraints=lambda x, y: [-x[0] - y[0], -x[0] + y[0] - 1],
            leader_bounds=([-0.5], [10]), follower_bounds=([-10], [11])), 0.0),
        # Clark & Westerberg (1990), Sect. 3.2.
        Published("cw_1990_02", "QP", "Clark & Westerberg 1990", lambda: so.Bilevel(
            1, 1, lambda x, y: (x[0] - 3) ** 2 + (y[0] - 2) ** 2, lambda x, y: (y[0] - 5) ** 2,
            follower_constraints=lambda x, y: [-2 * x[0] + y[0] - 1, x[0] - 2 * y[0] + 2,
                                               x[0] + 2 * y[0] - 14],
            leader_bounds=([0], [8]), follower_bounds=([0], [8])), 5.0),
        # Tuy, Migdalas & Hoai-Phuong (2007), J. Glob. Optim. 38, 527-554, Example 1.
        Published("tmh_2007_01", "LP", "Tuy et al. 2007", lambda: so.Bilevel(
            1, 1, lambda x, y: x[0] ** 2 + y[0] ** 2, lambda x, y: -y[0],
            follower_constraints=lambda x, y: [3 * x[0] + y[0] - 15, x[0] + y[0] - 7,
                                               x[0] + 3 * y[0] - 15],
            leader_bounds=([0], [10]), follower_bounds=([0], [10])), 22.5),
        # Bard (1988), Math. Program. 40, 15-27.
        Published("b_1988_01", "QP", "Bard 1988", lambda: so.Bilevel(
            1, 1, lambda x, y: (x[0] - 5) ** 2 + (2 * y[0] + 1) ** 2,
            lambda x, y: (y[0] - 1) ** 2 - 1.5 * x[0] * y[0],
            follower_constraints=lambda x, y: [-3 * x[0] + y[0] + 3, x[0] - 0.5 * y[0] - 4,
                                               x[0] + y[0] - 7],
            leader_bounds=([0], [INF]), follower_bounds=([0], [INF])), 17.0),
        # Shimizu & Aiyoshi (1981), IEEE TAC 26, 460-466, Example 1.
        Published("sa_1981_01", "QP", "Shimizu & Aiyoshi 1981", lambda: so.Bilevel(
            1, 1, lambda x, y: x[0] ** 2 + (y[0] - 10) ** 2,
            lambda x, y: (x[0] + 2 * y[0] - 30) ** 2,
            leader_constraints=lambda x, y: -x[0] + y[0],
            follower_constraints=lambda x, y: x[0] + y[0] - 20,
            leader_bounds=([0], [15]), follower_bounds=([0], [20])), 100.0),
        # Sahin & Ciric (1998), Comput. Chem. Eng. 23, 11-25: leader constraints only.
        Published("sc_1998_01", "QP", "Sahin & Ciric 1998", lambda: so.Bilevel(
            1, 1, lambda x, y: (x[0] - 3) ** 2 + (y[0] - 2) ** 2, lambda x, y: (y[0] - 5) ** 2,
            leader_constraints=lambda x, y: [-2 * x[0] + y[0] - 1, x[0] - 2 * y[0] + 2,
                                             x[0] + 2 * y[0] - 14],
            leader_bounds=([0], [8]), follower_bounds=([0], [10])), 9.0),
        # Bard (1998), Practical Bilevel Optimization, Example 7.2.1.
        Published("b_1998_02", "QP", "Bard 1998", lambda: so.Bilevel(
            2, 1, lambda x, y: 0.5 * (x[0] - 0.8) ** 2 + 0.5 * (x[1] - 0.2) ** 2
            + 0.5 * (y[0] - 1) ** 2,
            lambda x, y: 0.5 * y[0] ** 2 - y[0] - x[0] * y[0] + 2 * x[1] * y[0],
            leader_bounds=([0, 0], [1, 1]), follower_bounds=([0], [1])), 0.0),
        # Bard (1998), Example 7.2.2.
        Published("b_1998_03", "QP", "Bard 1998", lambda: so.Bilevel(
            2, 1, lambda x, y: 0.5 * (x[0] - 1) ** 2 + 0.5 * (x[1] - 0.4) ** 2
            + 0.5 * (y[0] - 0.8) ** 2,
            lambda x, y: 0.5 * y[0] ** 2 - y[0] - x[0] * y[0] + 3 * x[1] * y[0],
            leader_bounds=([0, 0], [1, 1]), follower_bounds=([0], [1])), 0.0),
        # Falk & Liu (1995), Math. Program. 70, 47-72.
        Published("fl_1995_01", "QP", "Falk & Liu 1995", lambda: so.Bilevel(
            2, 2, lambda x, y: x[0] ** 2 - 2 * x[0] + x[1] ** 2 - 2 * x[1] + y[0] ** 2
            + y[1] ** 2,
            lambda x, y: (y[0] - x[0]) ** 2 + (y[1] - x[1]) ** 2,
            leader_bounds=([0, 0], [10, 10]), follower_bounds=([0.5, 0.5], [1.5, 1.5])), -1.0),
        # Shimizu & Aiyoshi (1981), Example 2.
        Published("sa_1981_02", "QP", "Shimizu & Aiyoshi 1981", lambda: so.Bilevel(
            2, 2, lambda x, y: (x[0] - 30) ** 2 + (x[1] - 20) ** 2 - 20 * y[0] + 20 * y[1],
            lambda x, y: (x[0] - y[0]) ** 2 + (x[1] - y[1]) ** 2,
            leader_constraints=lambda x, y: [-x[0] - 2 * x[1] + 30, x[0] + x[1] - 25],
            leader_bounds=([0, 0], [25, 15]), follower_bounds=([0, 0], [10, 10])), 225.0),
        # Bard (1998), Example 8.1.3.
        Published("b_1998_04", "QP", "Bard 1998", lambda: so.Bilevel(
            1, 1, lambda x, y: (x[0] - 1) ** 2 + (y[0] - 1) ** 2,
            lambda x, y: 0.5 * y[0] ** 2 + 500 * y[0] - 50 * x[0] * y[0],
            leader_bounds=([-100], [100]), follower_bounds=([-100], [100])), 81.3279),
        # Bard (1998), Example 8.1.3 with y >= 0.
        Published("b_1998_05", "QP", "Bard 1998", lambda: so.Bilevel(
            1, 1, lambda x, y: (x[0] - 1) ** 2 + (y[0] - 1) ** 2,
            lambda x, y: 0.5 * y[0] ** 2 + 500 * y[0] - 50 * x[0] * y[0],
            leader_bounds=([-100], [100]), follower_bounds=([0], [100])), 1.0),
    ]


def _nlp_problems() -> list[Published]:
    return [
        # Amouzegar (1999), IEEE SMC-B 29, 771-777, Example 2 (Sinha & Deb TP3); the
        # paper's own -12.68 is not the global value (BASBLib).
        Published("a_1999_01", "NLP", "Amouzegar 1999", lambda: so.Bilevel(
            2, 2, lambda x, y: -x[0] ** 2 - 3 * x[1] ** 2 - 4 * y[0] + y[1] ** 2,
            lambda x, y: 2 * x[0] ** 2 + y[0] ** 2 - 5 * y[1],
            leader_constraints=lambda x, y: x[0] ** 2 + 2 * x[1] - 4,
            follower_constraints=lambda x, y: [
                -x[0] ** 2 + 2 * x[0] - x[1] ** 2 + 2 * y[0] - y[1] - 3,
                -x[1] - 3 * y[0] + 4 * y[1] + 4],
            leader_bounds=([0, 0], [10, 10]), follower_bounds=([0, 0], [10, 10])), -18.6787),
        # Lucchetti, Mignanego & Pieri (1987), Optimization 18, 857-866, Example 4.1:
        # the follower is indifferent at the optimum x = 1 (optimistic convention).
        Published("lmp_1987_01", "LP", "Lucchetti et al. 1987", lambda: so.Bilevel(
            1, 1, lambda x, y: 0.5 * (1 - x[0]) + x[0] * y[0], lambda x, y: (x[0] - 1) * y[0],
            leader_bounds=([0], [1]), follower_bounds=([0], [1])), 0.0),
        # Dempe (1992), Optimization 25, 341-354: a convex nonlinear follower
        # constraint y^2 <= x.  The recorded (1, 1), F = 31.25 (BOLIB) is the best KKT
        # point, not the optimum: the response is y = min(sqrt(x), 3), and on (0, 9]
        # F(x) = (x - 3.5)^2 + (sqrt(x) + 4)^2 has F' = 2x - 6 + 4/sqrt(x) >= 0, zero only
        # at x = 1 (where F'' = 0 too), so F falls towards x = 0: F* = 28.25 at (0, 0),
        # where y^2 <= x has no multiplier (no KKT point reaches it).
        Published("d_1992_01", "NLP", "Dempe 1992", lambda: so.Bilevel(
            1, 1, lambda x, y: (x[0] - 3.5) ** 2 + (y[0] + 4) ** 2,
            lambda x, y: (y[0] - 3) ** 2,
            follower_constraints=lambda x, y: y[0] ** 2 - x[0],
            leader_bounds=([0], [10])), 28.25),
    ]


PROBLEMS: list[Published] = _lp_problems() + _qp_problems() + _nlp_problems()


def by_name(name: str) -> Published:
    """The published problem called ``name``."""
    return next(p for p in PROBLEMS if p.name == name)
