"""turning_edge.py: the gain sets drawn about the tuned ones (within the bounds, by seed), the
per-carry table and the edge read off it, and bad input answered by a one-line error."""
from types import SimpleNamespace

import numpy as np
import pytest

from twmm_jax import turning_edge as TE
from twmm_jax.control import params as P


def test_drawn_sets_stay_in_bounds_and_repeat_by_seed():
    sets = TE.drawn_sets(P.PAPER, 20, 3.0, seed=5)
    for p in sets:
        P.validate(p)  # within params.BOUNDS, finite
    assert TE.drawn_sets(P.PAPER, 20, 3.0, seed=5) == sets
    assert TE.drawn_sets(P.PAPER, 20, 3.0, seed=6) != sets
    assert TE.drawn_sets(P.PAPER, 3, 0.0, seed=5) == [P.PAPER] * 3  # no spread: the tuned set itself
    untuned = [f for f in P.FIELDS if f not in P.TUNABLE]
    assert all(getattr(p, f) == getattr(P.PAPER, f) for p in sets for f in untuned)


def _trace(fallen, force):
    """A Trace-like object of (sets, carries, rows) with the given falls and a constant human force."""
    s, c, n = fallen.shape
    f = np.zeros((s, c, n, 3))
    f[..., 0] = force[..., None]
    return SimpleNamespace(fallen=fallen, f_hum=f, ctrl=np.ones((s, c, n, 6)), q0=np.full((s, c, n), -0.5),
                           t=np.broadcast_to(np.arange(n) * 0.01, (s, c, n)))


def test_table_and_edge_read_the_falls():
    names = ["paper", "table_iv", "tuned", "drawn0"]
    c = len(TE.EDGE_GRID)
    fallen = np.zeros((4, c, 5), bool)
    heavy = [j for j, g in enumerate(TE.EDGE_GRID) if g[0] >= 4.0 and g[1] == 0.45 and g[2] == 1.0]
    fallen[:, heavy, 3:] = True  # every set falls with 4 and 5 kg at 0.45 m/s, Tsuji's partner
    fallen[2, :, 4] = True  # the tuned set falls everywhere, at the last row
    force = np.broadcast_to(np.array([4.0, 3.0, 9.0, 2.0])[:, None], (4, c))
    rows = TE.table(names, [f"c{j}" for j in range(c)], _trace(fallen, force))
    assert [r["up"] for r in rows] == [0 if j in heavy else 3 for j in range(c)]
    assert all(r["best"] == ("drawn0" if r["up"] else None) for r in rows)
    assert all(r["tuned_fell_at"] == pytest.approx(0.03 if j in heavy else 0.04) for j, r in enumerate(rows))
    edges = {(e["speed"], e["factor"]): e for e in TE.edge(rows)}
    assert edges[(0.45, 1.0)]["lightest_dropped"] == 4.0 and edges[(0.45, 1.0)]["heaviest_carried"] == 3.0
    assert edges[(0.3, 2.0)]["lightest_dropped"] is None and edges[(0.3, 2.0)]["heaviest_carried"] == 5.0


@pytest.mark.parametrize("argv, message", [
    (["--draws", "-1"], "--draws must be a non-negative number of gain sets, got -1"),
    (["--spread", "nan"], "--spread must be a finite number >= 0, got nan"),
    (["--tuned", "/nonexistent/best_params.json"], "is not a file"),
])
def test_bad_input_is_one_line(capsys, argv, message):
    assert TE.main(argv) == 2
    assert message in capsys.readouterr().err
