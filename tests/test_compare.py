"""Arms over seeds (t2s.eval.compare): worked examples against hand computations, pairing by
seed, the grouping of a sweep's rows into arms, bad input, and the paired-differences plot."""
from __future__ import annotations

import json
import math

import pytest

from t2s import sweep
from t2s.eval import compare as C
from t2s.notebook_params import repo_root

T975 = {1: 12.7062047, 2: 4.3026527, 3: 3.1824463}   # t(0.975, df) from a t table


def test_t_quantile_matches_the_table():
    for df, t in T975.items():
        assert C.t_quantile(df + 1) == pytest.approx(t, abs=1e-6)
    with pytest.raises(ValueError, match="at least 2"):
        C.t_quantile(1)


def test_describe_worked_example_1_2_3():
    s = C.describe([1.0, 2.0, 3.0])
    # mean 2, sd 1, half-width t(0.975, 2) * 1 / sqrt(3) = 4.303 * 0.577 = 2.484
    assert s["n"] == 3 and s["mean"] == pytest.approx(2.0) and s["sd"] == pytest.approx(1.0)
    assert s["half_width"] == pytest.approx(4.3026527 / math.sqrt(3), abs=1e-6)
    assert s["half_width"] == pytest.approx(2.484, abs=1e-3)
    assert s["ci95"] == pytest.approx([2 - 2.484138, 2 + 2.484138], abs=1e-5)
    assert s["note"] == ""


def test_describe_one_seed_gives_no_interval_and_says_so():
    s = C.describe([5.0])
    assert s["mean"] == 5.0 and s["sd"] is None and s["ci95"] is None
    assert "no interval" in s["note"]
    assert C.verdict(s) == C.NOT_SEPARATED
    assert C.format_interval(s["ci95"]) == "no interval (1 seed)"
    assert C.format_mean_sd(s) == "5.000"


ARMS = {"A": {"seed": [0, 1, 2], "run": ["a0", "a1", "a2"], "mAP": [3.0, 5.0, 4.0]},
        "B": {"seed": [0, 1, 3], "run": ["b0", "b1", "b3"], "mAP": [1.0, 2.0, 9.0]}}


def test_paired_by_seed_drops_the_seeds_one_arm_lacks():
    d = C.paired_difference(ARMS, "A", "B", "mAP")
    # seeds 0 and 1 pair: differences 2 and 3 -> mean 2.5, sd 0.7071,
    # half-width t(0.975, 1) * 0.7071 / sqrt(2) = 12.706 * 0.5 = 6.353
    assert d["seeds"] == [0, 1] and d["n"] == 2
    assert d["dropped_seeds"] == {"A": [2], "B": [3]}
    assert "seed 2 only in A: dropped" in d["note"] and "seed 3 only in B" in d["note"]
    assert d["mean"] == pytest.approx(2.5) and d["sd"] == pytest.approx(math.sqrt(0.5))
    assert d["half_width"] == pytest.approx(12.7062047 * 0.5, abs=1e-5)
    assert d["ci95"] == pytest.approx([2.5 - 6.3531, 2.5 + 6.3531], abs=1e-4)
    assert d["verdict"] == "not separated" and d["pair"] == "A - B"


def test_verdict_is_called_only_when_the_interval_excludes_zero():
    up = {"A": {"seed": [0, 1, 2], "m": [2.0, 3.0, 4.0]},
          "B": {"seed": [0, 1, 2], "m": [0.0, 0.0, 0.0]}}
    d = C.paired_difference(up, "A", "B", "m")   # differences 2, 3, 4: [0.516, 5.484]
    assert d["ci95"] == pytest.approx([3 - 2.484138, 3 + 2.484138], abs=1e-5)
    assert d["verdict"] == "separated (+)"
    assert C.paired_difference(up, "B", "A", "m")["verdict"] == "separated (-)"
    assert C.verdict({"ci95": [-0.1, 5.0]}) == "not separated"


def test_identical_arms_have_a_zero_width_interval():
    same = {"A": {"seed": [0, 1, 2], "m": [1.0, 4.0, 2.0]},
            "B": {"seed": [2, 1, 0], "m": [2.0, 4.0, 1.0]},       # same values, other order
            "C": {"seed": [0, 1, 2], "m": [2.0, 5.0, 3.0]}}      # A + 1 on every seed
    d = C.paired_difference(same, "A", "B", "m")
    assert d["sd"] == 0.0 and d["ci95"] == [0.0, 0.0] and d["verdict"] == "not separated"
    d = C.paired_difference(same, "C", "A", "m")
    assert d["ci95"] == pytest.approx([1.0, 1.0]) and d["verdict"] == "separated (+)"


def test_one_common_seed_gives_no_interval_and_no_verdict():
    arms = {"A": {"seed": [0, 1], "m": [1.0, 2.0]}, "B": {"seed": [1, 5], "m": [0.5, 3.0]}}
    d = C.paired_difference(arms, "A", "B", "m")
    assert d["n"] == 1 and d["mean"] == 1.5 and d["ci95"] is None
    assert d["verdict"] == "not separated"
    assert "no interval" in d["note"] and "seed 0 only in A" in d["note"]


def test_tables_over_arms_and_metrics():
    rows = C.arm_table(ARMS, ["mAP"])
    assert [(r["arm"], r["n"]) for r in rows] == [("A", 3), ("B", 3)]
    assert rows[0]["mean"] == pytest.approx(4.0) and rows[0]["seeds"] == [0, 1, 2]
    pairs = C.paired_table(ARMS, "B", ["mAP"])
    assert [p["pair"] for p in pairs] == ["A - B"]


def test_text_tables():
    arms = {"A": {**ARMS["A"], "train.step": [8.0, 8.0, 10.0]}, "B": ARMS["B"],
            "D": {"seed": [0], "mAP": [1.0]}}
    head, body = C.arm_table_text(arms, ["mAP"])
    assert head == ["arm", "seeds (n)", "steps", "mAP: mean ± sd [95 % CI]"]
    assert body[0] == ["A", "0, 1, 2 (3)", "8-10", "4.000 ± 1.000 [1.516, 6.484]"]
    assert body[2] == ["D", "0 (1)", "-", "1.000 [no interval: 1 seed]"]
    same = {"A": {"seed": [0, 1], "train.step": [8.0, 8.0], "m": [1.0, 2.0]}}
    assert C.arm_table_text(same, ["m"])[1][0][2] == "8"
    arms["D"]["gap"] = [float("nan")]
    arms["A"]["gap"] = arms["B"]["gap"] = [1.0, 2.0, 3.0]
    assert C.complete_metrics(arms, ["mAP", "gap", "train.step"]) == (["mAP"],
                                                                       ["gap", "train.step"])
    head, body = C.paired_table_text(C.paired_table(arms, "B", ["mAP"]))
    assert head[-2:] == ["verdict", "note"]
    assert body[0][:7] == ["A - B", "mAP", "0, 1 (2)", "2.500", "0.707", "[-3.853, 8.853]",
                           "not separated"]
    assert body[1][5:7] == ["no interval (1 seed)", "not separated"]


def test_bad_input_has_clear_errors():
    with pytest.raises(ValueError, match=r"unknown baseline arm 'Z'; arms: A, B"):
        C.paired_difference(ARMS, "A", "Z", "mAP")
    with pytest.raises(ValueError, match=r"unknown arm 'Z'; arms: A, B"):
        C.describe_arm(ARMS, "Z", "mAP")
    with pytest.raises(ValueError, match=r"arm 'A' has no metric 'AP'; metrics: mAP"):
        C.describe_arm(ARMS, "A", "AP")
    with pytest.raises(ValueError, match=r"no arm has metric 'AP'"):
        C.paired_table(ARMS, "B", ["AP"])
    bad = {"A": {"seed": [0, 1], "m": [1.0, float("nan")]},
           "B": {"seed": [0, 1], "m": [1.0, None]}}
    with pytest.raises(ValueError, match=r"arm 'A', m: seed 1 is nan, not a finite number"):
        C.describe_arm(bad, "A", "m")
    with pytest.raises(ValueError, match=r"arm 'A', m: seed 1 is nan"):
        C.paired_difference(bad, "A", "B", "m")
    with pytest.raises(ValueError, match=r"value 1 is inf"):
        C.describe([1.0, math.inf])
    with pytest.raises(ValueError, match=r"value 0 is 'x'"):
        C.describe(["x"])
    with pytest.raises(ValueError, match="no values"):
        C.describe([])
    with pytest.raises(ValueError, match=r"share no seed"):
        C.paired_difference({"A": {"seed": [0], "m": [1.0]}, "B": {"seed": [1], "m": [1.0]}},
                            "A", "B", "m")
    with pytest.raises(ValueError, match=r"2 values for 3 seeds"):
        C.describe_arm({"A": {"seed": [0, 1, 2], "m": [1.0, 2.0]}}, "A", "m")
    with pytest.raises(ValueError, match="no arms to compare"):
        C.arm_table({}, ["m"])


# --------------------------------------------------------------------------------------
# Sweep rows -> arms
# --------------------------------------------------------------------------------------
PARAMS = ["preset", "fusion", "seed", "out_dir"]


def _row(fusion, seed, status="ok", **metrics):
    return {"run": f"fusion={fusion},seed={seed}", "status": status, "preset": "tiny",
            "fusion": fusion, "seed": seed, "out_dir": f"/x/{fusion}{seed}",
            "duration_s": 10.0 + seed, **metrics, "error": ""}


def test_rows_group_into_arms_over_seeds():
    rows = [_row("sum", 1, **{"EAA.mAP": 2.0, "grounding.mode": "oriented", "latency_ms": 5.0}),
            _row("sum", 0, **{"EAA.mAP": 1.0, "grounding.mode": "oriented", "latency_ms": None}),
            _row("spma", 0, **{"EAA.mAP": 4.0}), _row("spma", 1, **{"EAA.mAP": 3.0}),
            _row("spma", 2, status="failed")]
    arms = C.group_runs(rows, PARAMS)
    assert list(arms) == ["fusion=sum", "fusion=spma"]
    s = arms["fusion=sum"]
    # seeds sorted, the metric lists follow them; text columns and parameters are not metrics
    assert s["seed"] == [0, 1] and s["run"] == ["fusion=sum,seed=0", "fusion=sum,seed=1"]
    assert s["EAA.mAP"] == [1.0, 2.0] and s["duration_s"] == [10.0, 11.0]
    assert math.isnan(s["latency_ms"][0]) and s["latency_ms"][1] == 5.0
    assert not {"grounding.mode", "preset", "fusion", "out_dir", "error"} & set(s)
    assert arms["fusion=spma"]["seed"] == [0, 1]            # the failed run is left out
    d = C.paired_difference(arms, "fusion=spma", "fusion=sum", "EAA.mAP")
    assert d["mean"] == pytest.approx(2.0) and d["sd"] == pytest.approx(math.sqrt(2))
    params = C.arm_parameters(rows, PARAMS)
    assert params["fusion=sum"] == {"preset": "tiny", "fusion": "sum"}
    assert C.find_arm("fusion=sum", params) == "fusion=sum"
    assert C.find_arm({"fusion": "spma"}, params) == "fusion=spma"
    assert C.find_arm("preset=tiny, fusion=spma", params) == "fusion=spma"
    # only the seed varies: one arm
    assert list(C.group_runs(rows[:2], PARAMS)) == ["all"]


def test_grouping_and_baseline_errors():
    rows = [_row("sum", 0, m=1.0), _row("sum", 0, m=2.0)]
    rows[1]["run"] = "copy"
    with pytest.raises(ValueError, match=r"arm 'all': seed 0 appears more than once "
                                         r"\(runs fusion=sum,seed=0, copy\)"):
        C.group_runs(rows, PARAMS)
    params = C.arm_parameters([_row("sum", 0), _row("spma", 0)], PARAMS)
    with pytest.raises(ValueError, match=r"baseline 'preset=tiny' matches 2 arms"):
        C.find_arm("preset=tiny", params)
    with pytest.raises(ValueError, match=r"baseline 'fusion=gmu' matches no arm; arms: "
                                         r"fusion=sum, fusion=spma"):
        C.find_arm("fusion=gmu", params)
    with pytest.raises(ValueError, match=r"'fuson' is not an arm parameter"):
        C.find_arm("fuson=sum", params)
    with pytest.raises(ValueError, match=r"not an arm .* nor a selection"):
        C.find_arm("sum", params)


def _fake_run(out, name, params, metrics, train):
    d = out / name
    d.mkdir(parents=True)
    (d / "status.json").write_text(json.dumps({"status": "ok", "params": params,
                                               "duration_s": 3.0}))
    (d / "metrics.json").write_text(json.dumps({"params": params, "metrics": metrics,
                                                "train": train}))


def test_collect_records_the_parameters_and_the_training_steps(tmp_path):
    runs = []
    for fusion in ("sum", "spma"):
        for seed in (0, 1):
            p = {"fusion": fusion, "seed": seed}
            r = sweep.Run(f"fusion={fusion},seed={seed}", p)
            runs.append(r)
            _fake_run(tmp_path, r.name, p, {"EAA": {"mAP": 1.0 + seed + (fusion == "spma")}},
                      {"step": 8, "train_time_s": 2.5 + seed, "losses": {"total": 1.0}})
    res = sweep.collect(tmp_path, runs)
    assert res["params"] == ["fusion", "seed"]
    row = res["rows"][1]
    assert row["train.step"] == 8 and row["train.train_time_s"] == 3.5
    assert "train.losses.total" not in row
    arms = C.group_runs(res["rows"], res["params"])
    assert list(arms) == ["fusion=sum", "fusion=spma"]
    assert arms["fusion=sum"]["train.step"] == [8.0, 8.0]
    d = C.paired_difference(arms, "fusion=spma", "fusion=sum", "EAA.mAP")
    assert d["ci95"] == [1.0, 1.0] and d["verdict"] == "separated (+)"
    # the params are read back from sweep.json's runs when collect is called on the folder
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": [r.__dict__ for r in runs]}))
    assert sweep.collect(tmp_path)["params"] == ["fusion", "seed"]


def test_a_grid_can_vary_the_training_seed():
    nb = repo_root() / "notebooks" / "02_train.ipynb"
    runs = sweep.Grid(base={"preset": "tiny"}, grid={"fusion": ["sum", "spma"],
                                                      "seed": [0, 1]}).expand()
    sweep.check_runs(runs, nb)           # 'seed' is a declared int parameter of 02_train
    assert [r.name for r in runs] == ["fusion=sum,seed=0", "fusion=sum,seed=1",
                                      "fusion=spma,seed=0", "fusion=spma,seed=1"]


# --------------------------------------------------------------------------------------
# The forest plot
# --------------------------------------------------------------------------------------
def test_plot_paired_differences_returns_a_figure_without_pyplot(monkeypatch):
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    from t2s.viz import plots
    from t2s.viz.canvas import to_png

    def refuse(*a, **k):
        raise AssertionError("pyplot's global figure state was used")
    for name in ("figure", "subplots", "gcf", "gca", "subplot", "show"):
        monkeypatch.setattr(plt, name, refuse)
    arms = {"A": {"seed": [0, 1, 2], "m": [2.0, 3.0, 4.0], "k": [1.0, 1.0, 1.0]},
            "B": {"seed": [0, 1, 2], "m": [0.0, 0.0, 0.0], "k": [1.0, 1.0, 1.0]},
            "D": {"seed": [0], "m": [1.0], "k": [1.0]}}
    pairs = C.paired_table(arms, "B", ["m", "k"])
    fig = plots.plot_paired_differences(pairs)
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["A - B  (n=3)", "D - B  (n=1)"]
    assert any(abs(line.get_xdata()[0]) < 1e-12 for line in ax.get_lines())   # 0 marked
    assert to_png(fig)[:4] == b"\x89PNG"
    assert plt.get_fignums() == []
    empty = plots.plot_paired_differences([])
    assert isinstance(empty, Figure) and to_png(empty)[:4] == b"\x89PNG"


def test_notebook_03s_default_sweep_has_two_arms_of_two_seeds():
    """03_ablations runs sweeps/ci/smoke.yaml by default: its tables and figure of paired
    differences need at least 2 arms with at least 2 seeds each."""
    runs = sweep.load_grid(repo_root() / "sweeps" / "ci" / "smoke.yaml").expand()
    rows = [{"run": r.name, "status": "ok", **r.params, "m": 1.0} for r in runs]
    arms = C.group_runs(rows, sorted({k for r in runs for k in r.params}))
    assert len(arms) >= 2 and all(len(a["seed"]) >= 2 for a in arms.values()), arms
