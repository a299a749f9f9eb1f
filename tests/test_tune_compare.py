"""tune.compare: every method gets the same rollout budget, a DIR keeps its configuration, its own
flags are refused as pass-through, and (slow) the black-box pair end to end, judged the same way."""
import json

import pandas as pd
import pytest

from tune import compare as CMP
from tune import config as C


def test_every_method_gets_the_cpu_defaults_budget():
    cfg = C.resolve(C.defaults(gpu=False))  # 17 parameters, 2,808 rollouts, 9 scenarios
    plan = CMP.plan(cfg, 9)
    polish = cfg["tune"]["polish"]  # CMA-ES's compass steps, inside its budget
    assert plan["gradient"] == {"starts": 24, "iterations": 13, "polish": 0}  # twice CMA-ES's 4 + 3 ln 17 = 12 a generation
    assert plan["cmaes"] == {"budget": 2808, "popsize": 24, "polish": polish}
    assert plan["random"] == {"budget": 2808, "popsize": 24, "polish": 0}
    spent = {m: (p.get("budget") or p["starts"] * p["iterations"] * 9) for m, p in plan.items()}
    assert set(spent.values()) == {2808}


def test_cmaes_keeps_its_polish_in_the_same_budget_and_the_others_have_none():
    from tune import methods as M

    cfg = C.resolve(C.merge(C.defaults(gpu=False), {"tune": {"polish": 2}}))
    plan = CMP.plan(cfg, 9)
    assert plan["cmaes"]["polish"] == 2 and plan["gradient"]["polish"] == plan["random"]["polish"] == 0
    t = {**cfg["tune"], **plan["cmaes"]}  # 2 steps of 34 candidates x 9 scenarios, then 10 generations of 24
    assert M.generations_for("cmaes", t, 17, 9) == 10 and M.iterations_for("cmaes", t, 17, 9) == 12
    assert 10 * 24 * 9 + 2 * 34 * 9 <= 2808


def test_a_budget_between_iterations_is_rounded_down_for_all_and_too_small_is_an_error():
    cfg = C.resolve(C.merge(C.defaults(gpu=False), {"tune": {"budget": 80, "popsize": 6}}))
    plan = CMP.plan(cfg, 3)  # 18 rollouts an iteration: 4 iterations, 72 rollouts
    assert plan["gradient"] == {"starts": 6, "iterations": 4, "polish": 0} and plan["cmaes"]["budget"] == 72
    small = C.resolve(C.merge(C.defaults(gpu=False), {"tune": {"budget": 10}}))
    with pytest.raises(ValueError, match="buys no iteration of 24 candidates x 3 scenarios"):
        CMP.plan(small, 3)


@pytest.mark.parametrize("flag", ["--method=cmaes", "--out", "--resume", "--no-evaluate"])
def test_its_own_flags_are_refused_as_pass_through(flag):
    with pytest.raises(ValueError, match=f"{flag.split('=')[0]} is set by tune.compare itself"):
        CMP._resolved([flag, "x"] if flag in ("--out", "--resume") else [flag])


def test_unknown_method_and_a_changed_configuration_are_errors(tmp_path, capsys):
    assert CMP.main(["--out", str(tmp_path), "--methods", "gradient,annealing"]) == 2
    assert "unknown method 'annealing' in --methods" in capsys.readouterr().err
    assert CMP.main(["--out", str(tmp_path), "--judge-horizon", "-1"]) == 2
    assert "--judge-horizon must be >= 0 seconds, got -1" in capsys.readouterr().err
    cfg, _ = CMP._resolved([])
    import tomli_w

    (tmp_path / CMP.COMPARE).write_bytes(tomli_w.dumps(CMP._shared(cfg)).encode())
    # the same configuration passes the check (and would search); another one stops before anything runs
    assert CMP.main(["--out", str(tmp_path), "--horizon", "5", "--no-judge"]) == 2
    err = capsys.readouterr().err
    assert "was started with another configuration (differs in tune.horizon)" in err
    assert not (tmp_path / "gradient").exists()


@pytest.mark.slow
def test_black_box_pair_end_to_end_on_one_budget(tmp_path, capsys):
    out = tmp_path / "cmp"
    flags = ["--horizon", "0.05", "--scenarios.names", "paper", "--scenarios.n_random", "0", "--evaluate.n_random", "0",
             "--budget", "8",
             "--popsize", "4", "--no-progress"]
    assert CMP.main(["--out", str(out), "--methods", "cmaes,random", "--judge-horizon", "0.1", *flags]) == 0
    df = pd.read_csv(out / "compare.csv")
    assert df["method"].tolist() == ["cmaes", "random"]
    assert (df["rollouts"] == 8).all()  # two iterations of 4 candidates x 1 scenario each
    for m in ("cmaes", "random"):
        ev = pd.read_csv(out / m / "evaluation.csv")
        row = df[df["method"] == m].iloc[0]
        tuned = ev[(ev["group"] == "held_out") & (ev["params"] == "tuned")].iloc[0]
        assert row["held_out_force_rms"] == pytest.approx(tuned["force_rms"])
        assert json.loads((out / m / "compare_judged.json").read_text())["engine"] == "c"
        # the re-scored training loss is the run's own (both on the C engine here; float64 against float64)
        assert row["train_loss"] == pytest.approx(row["train_loss_run"], rel=1e-6)
    assert "not yet run" in capsys.readouterr().err  # the gradient is named as missing, not silently left out
    # a second call keeps both runs and their judging: nothing is searched again
    before = (out / "cmaes" / "history.parquet").stat().st_mtime
    assert CMP.main(["--out", str(out), "--methods", "cmaes,random", "--judge-horizon", "0.1", *flags]) == 0
    assert (out / "cmaes" / "history.parquet").stat().st_mtime == before


def test_a_stopped_run_is_reported_with_what_it_spent_not_judged(tmp_path):
    run = tmp_path / "gradient"
    run.mkdir()
    rows = [{"iteration": i, "start": s, "loss": 3.0 - i - 0.1 * s - (10 if (i, s) == (1, 1) else 0), "finite": True,
             "fell": float((i, s) == (1, 1)), "rollouts": (i + 1) * 6, "elapsed_s": 100.0 * (i + 1)}
            for i in range(2) for s in range(2)]
    pd.DataFrame(rows).to_parquet(run / "history.parquet")
    (run / CMP.RUN_INFO).write_text(json.dumps({"calls": [{"device": "1 x NVIDIA H100", "wall_s": 250.0, "exit": 130}]}))
    df = CMP.progress(tmp_path, ["gradient"], {"gradient": 9})
    r = df.iloc[0]
    assert r["status"] == "stopped after 2 of 9 iterations" and r["rollouts"] == 12 and r["search_s"] == 200.0
    assert r["train_loss_run"] == pytest.approx(2.0)  # the fallen (1, 1) is not a best, however low
    assert r["start_loss_run"] == pytest.approx(2.9) and r["devices"] == "1 x NVIDIA H100"
    assert "gradient: stopped after 2 of 9 iterations (12 rollouts, 200 s of search on 1 x NVIDIA H100)" in \
        CMP.format_table(df)


def test_the_table_keeps_its_columns_beside_a_stopped_run():
    """A stopped row's missing columns turn the finished rows' counts into floats, and a fallen
    run's balance can pass 100 rad: neither may shift the printed columns."""
    import pandas as pd

    cols = {"method": "cmaes", "status": "finished", "rollouts": 24, "search_s": 10.0, "devices": "1 x cpu",
            "wall_s": 12.0, "train_loss": 1.5, "train_loss_run": 1.5, "paper_gains_train_loss": 2.9,
            "judge": "c engine, float64"}
    for grp in CMP.JUDGED:
        cols.update({f"{grp}_vs_paper": -0.3, f"{grp}_vs_paper_upright": -0.3, f"{grp}_falls": 0,
                     f"{grp}_paper_falls": 1, f"{grp}_force_peak": 12.0, f"{grp}_paper_force_peak": 23.0,
                     f"{grp}_balance_rms": 0.006, f"{grp}_paper_balance_rms": 0.0055})
    fallen = {**cols, "method": "random", "paper_falls": 1, "paper_balance_rms": 511.2234}
    stopped = {"method": "gradient", "status": "stopped after 3 of 9 iterations", "rollouts": 108,
               "search_s": 461.0, "devices": "1 x H100", "train_loss_run": 2.27, "start_loss_run": 2.74}
    lines = CMP.format_table(pd.DataFrame([cols, fallen, stopped])).splitlines()
    header, cmaes, random = lines[1], lines[2], lines[3]
    assert "0.0 " not in cmaes and " 511.2234     1 " in random
    for row in (cmaes, random):  # every falls count ends where its header does
        ends = [i + len("falls") for i in range(len(header)) if header.startswith("falls", i)]
        assert len(ends) == 3 and all(row[e - 1].isdigit() for e in ends)
