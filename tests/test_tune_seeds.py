"""tune/seeds.py: each seed's tuned gains judged against the working paper gains from its
evaluation.csv (the checks computed here by hand), finished seeds kept, bad input refused."""
import json

import pandas as pd
import pytest

from tune import seeds as SD

COLUMNS = ("group", "params", "scenarios", "force_rms", "force_peak", "balance_rms", "falls", "v_ratio", "upright",
           "burden_vs_paper_upright")


def _evaluation(path, tuned: dict, paper: dict) -> None:
    """An evaluation.csv with tune.evaluate's columns: paper and tuned rows in each group."""
    rows = []
    for group in SD.GROUPS:
        for name, values in (("paper", paper), ("tuned", tuned)):
            rows.append({"group": group, "params": name, "scenarios": 3, **values[group]})
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows, columns=COLUMNS).to_csv(path, index=False)


def _group(rms, peak=20.0, balance=0.01, falls=0, v=0.3, upright=-0.4):
    return {"force_rms": rms, "force_peak": peak, "balance_rms": balance, "falls": falls, "v_ratio": v,
            "upright": 3 - falls, "burden_vs_paper_upright": upright}


PAPER = {g: _group(10.0) for g in SD.GROUPS}


def test_checks_against_the_paper_gains(tmp_path):
    good = {"paper": _group(4.0, v=0.4), "held_out": _group(5.0), "partners": _group(7.0),
            "turning": _group(10.0)}  # -60, -50, -30, 0 %
    bad = {"paper": _group(4.0, v=0.6), "held_out": _group(5.1, peak=21.0), "partners": _group(6.0, falls=1),
           "turning": _group(10.1)}
    _evaluation(tmp_path / "seed0" / "evaluation.csv", good, PAPER)
    _evaluation(tmp_path / "seed3" / "evaluation.csv", bad, PAPER)
    df = SD.judge(tmp_path, [0, 3]).set_index(["seed", "group"])
    assert df["ok"].loc[0].all()
    assert df.loc[(0, "paper"), "force_cut"] == pytest.approx(0.6)
    assert not df.loc[(3, "paper"), "ok_reconfigures"] and df.loc[(3, "paper"), "ok_force"]
    assert not df.loc[(3, "held_out"), "ok_force"] and not df.loc[(3, "held_out"), "ok_peak"]
    assert not df.loc[(3, "partners"), "ok_no_fall"] and df.loc[(3, "partners"), "ok_force"]
    assert not df.loc[(3, "turning"), "ok_force"] and df.loc[(3, "turning"), "ok_no_fall"]  # 1 % more force
    text = SD.format_table(df.reset_index())
    assert "seeds meeting every check: 1 of 2 (seed 0)" in text  # seed 0 meets them, seed 3 does not
    assert "x (reconfigures)" in text and "x (force, peak)" in text


def test_finished_seeds_are_kept_and_the_table_written(tmp_path, capsys):
    for s in (1, 2):
        _evaluation(tmp_path / f"seed{s}" / "evaluation.csv", {g: _group(2.0) for g in SD.GROUPS}, PAPER)
    (tmp_path / SD.SEEDS).write_text(json.dumps({"seeds": [1, 2], "flags": ["--budget", "8"], "calls": {}}))
    assert SD.main(["--out", str(tmp_path), "--seeds", "1,2", "--budget", "8"]) == 0
    err = capsys.readouterr().err
    assert "seed 1: finished" in err and "seed 2: finished" in err
    table = pd.read_csv(tmp_path / "seeds.csv")
    assert list(table["seed"]) == [1] * len(SD.GROUPS) + [2] * len(SD.GROUPS) and table["ok"].all()


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0,x"], "--seeds takes non-negative integers, got 'x'"),
    (["--seeds", "1,1"], "--seeds repeats a seed"),
    (["--seeds", ""], "--seeds is empty"),
    (["--seed", "3"], "--seed is set by tune.seeds itself"),
    (["--resume", "x"], "--resume is set by tune.seeds itself"),
])
def test_bad_input_is_one_line(tmp_path, capsys, argv, message):
    assert SD.main(["--out", str(tmp_path / "d"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_other_flags_on_a_started_directory_and_a_foreign_directory_are_refused(tmp_path, capsys):
    (tmp_path / SD.SEEDS).write_text(json.dumps({"seeds": [0, 1], "flags": [], "calls": {}}))
    assert SD.main(["--out", str(tmp_path), "--seeds", "0,1", "--budget", "8"]) == 2
    assert "was started with --seeds 0,1 and flags (none)" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "best_params.json").write_text("{}")
    assert SD.main(["--out", str(other)]) == 2
    assert "not empty and not a tune.seeds directory" in capsys.readouterr().err


def test_the_upright_saving_and_the_figure(tmp_path, monkeypatch):
    """The saving where neither set fell is carried beside the checks (not one of them), and
    seeds.png draws each seed's saving per group, hatched where the tuned gains fall."""
    _evaluation(tmp_path / "seed0" / "evaluation.csv", {g: _group(8.0, upright=-0.45) for g in SD.GROUPS}, PAPER)
    _evaluation(tmp_path / "seed1" / "evaluation.csv",
                {g: _group(6.0, falls=int(g == "partners"), upright=-0.1) for g in SD.GROUPS}, PAPER)
    df = SD.judge(tmp_path, [0, 1])
    assert df["force_cut_upright"].tolist() == pytest.approx([0.45] * 4 + [0.1] * 4)
    assert "-45%" in SD.format_table(df).splitlines()[1]
    from twmm_jax import plots
    saved, real_save = {}, plots.save

    def keep(fig, path):
        saved["fig"] = fig
        return real_save(fig, path)

    monkeypatch.setattr(plots, "save", keep)
    path = SD.figure(df, tmp_path / SD.FIGURE)
    assert path.stat().st_size > 10_000
    axes = saved["fig"].axes
    assert [a.get_title() for a in axes] == [f"{g} (3)" for g in SD.GROUPS]
    for ax, group in zip(axes, SD.GROUPS):
        bars = ax.patches
        assert [b.get_height() for b in bars] == pytest.approx([20.0, 40.0])  # 8 and 6 N against 10
        assert [bool(b.get_hatch()) for b in bars] == [False, group == "partners"]
