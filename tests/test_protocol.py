"""The experiment protocol (issue 11): the schedule's horizon, weight averaging, training-time
modality dropout, SPMA's Top-K warm-up, gates by cue set, the split check, claims.py."""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from benchmark_script import load_benchmark
from engine_root import make_tiny_root
from t2s.config import ConfigError, load_config
from t2s.data.dataset import GroundingDataset, collate, droppable_modalities
from t2s.data.kitti import Labels, format_labels
from t2s.data.stats import format_valid_boxes, valid_boxes
from t2s.engine import train as train_mod
from t2s.engine.checkpoint import load_checkpoint
from t2s.engine.ema import ema_factor
from t2s.engine.infer import evaluate_checkpoint, gates_by_cue
from t2s.engine.train import LR_FLOOR, lr_factor, lr_horizon, schedule_factor, train
from t2s.geometry import alpha_from_rot
from t2s.models.fusion import build_fusion, sample_keep, set_topk_warmup
from t2s.models.tsformer import build_model

REPO = Path(__file__).resolve().parents[1]
CUES = [["lidar"], ["camera", "lidar"], ["radar", "lidar"], [], ["lidar"], ["radar"]]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """The hand-made engine root (8 train / 4 val frames) with cue sidecars."""
    r = make_tiny_root(tmp_path_factory.mktemp("protocol") / "root", n_train=8, n_val=4)
    meta = r / "lidar" / "training" / "prompt_meta"
    meta.mkdir(exist_ok=True)
    for i in range(12):
        (meta / f"{i:05d}.json").write_text(json.dumps({"cues": CUES[i % len(CUES)]}))
    return r


def no_eval(model, cfg, max_frames):
    return {}


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", "train.deterministic=true",
                                "train.eval_at_end=false", "data.flip_prob=0.0", *extra])


def _log(run):
    return [json.loads(ln) for ln in (Path(run) / "log.jsonl").read_text().splitlines()]


def _same(a: dict, b: dict, exact=True) -> bool:
    return all((torch.equal(a[k], b[k]) if exact else
                torch.allclose(a[k].double(), b[k].double(), rtol=1e-5, atol=1e-7))
               for k in a)


# -- the schedule decays to the end of the budget -------------------------------------------------
@pytest.mark.parametrize("warmup", [0, 3])
def test_cosine_gives_the_floor_at_the_last_step_of_the_budget(warmup):
    total = 10
    factors = [lr_factor(s, total, "cosine", warmup) for s in range(total)]
    assert factors[-1] == pytest.approx(LR_FLOOR, abs=1e-12)
    assert factors[warmup] == pytest.approx(1.0) and min(factors) == factors[-1]
    assert all(a >= b for a, b in zip(factors[warmup:], factors[warmup + 1:]))
    assert schedule_factor(1.0, "cosine") == pytest.approx(LR_FLOOR)
    assert schedule_factor(0.5, "step", (0.5,)) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="unknown train.scheduler 'cosin'"):
        schedule_factor(0.0, "cosin")


def test_the_horizon_is_the_budget_that_is_set():
    t = SimpleNamespace
    assert lr_horizon(t(max_steps=100, time_budget_s=600.0)) == "steps"
    assert lr_horizon(t(max_steps=0, time_budget_s=600.0)) == "time"
    assert lr_horizon(t(max_steps=0, time_budget_s=0.0)) == "steps"   # epochs


def test_training_logs_the_floor_at_its_last_step(root, tmp_path):
    cfg = _cfg(root, "train.max_steps=4", "train.scheduler=cosine", "train.warmup_steps=1")
    summary = train(cfg, tmp_path / "run", progress=False, evaluate_fn=no_eval)
    lrs = [r["lr"] for r in _log(tmp_path / "run") if r["event"] == "train"]
    assert len(lrs) == 4 and lrs[-1] == pytest.approx(cfg.train.lr * LR_FLOOR, rel=1e-9)
    assert summary["total_steps"] == 4 and summary["train_time_s"] > 0
    assert summary["wall_s"] >= summary["train_time_s"] * 0.5


def test_time_budget_sets_the_lr_from_the_time_spent():
    """With time as the budget, a step's lr is the schedule at the share of it spent (after
    the warm-up, which counts steps)."""
    tcfg = load_config("tiny", ["train.time_budget_s=100", "train.max_steps=0",
                                "train.scheduler=cosine", "train.warmup_steps=2"]).train
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=tcfg.lr)
    sched = train_mod.build_scheduler(opt, tcfg, total_steps=10 ** 6)
    fake = SimpleNamespace(horizon=lr_horizon(tcfg), tcfg=tcfg, optimizer=opt, step=0,
                           train_time=0.0)
    assert fake.horizon == "time"
    assert train_mod.Trainer.set_lr(fake) == pytest.approx(tcfg.lr * LR_FLOOR)   # warm-up
    for step, spent in [(2, 0.0), (3, 50.0), (4, 100.0), (5, 250.0)]:
        while sched.last_epoch < step:
            opt.step()
            sched.step()
        fake.step, fake.train_time = step, spent
        want = tcfg.lr * schedule_factor(spent / 100.0, "cosine")
        assert train_mod.Trainer.set_lr(fake) == pytest.approx(want)
    assert want == pytest.approx(tcfg.lr * LR_FLOOR)


def test_bad_protocol_options_name_the_key(root):
    with pytest.raises(ConfigError, match="train.ema_decay must be in"):
        _cfg(root, "train.ema_decay=1.5")
    with pytest.raises(ConfigError, match="train.modality_dropout must be in"):
        _cfg(root, "train.modality_dropout=-0.1")
    with pytest.raises(ConfigError, match="model.topk_warmup_steps must be >= 0"):
        _cfg(root, "model.topk_warmup_steps=-1")


# -- weight averaging -----------------------------------------------------------------------------
def _record_weights(monkeypatch) -> list:
    """The trained model's weights after every optimisation step (and before the first)."""
    seen = []
    real = train_mod.Trainer.train_step

    def spy(self, batch):
        if not seen:
            seen.append({k: v.detach().clone() for k, v in self.model.state_dict().items()})
        out = real(self, batch)
        seen.append({k: v.detach().clone() for k, v in self.model.state_dict().items()})
        return out
    monkeypatch.setattr(train_mod.Trainer, "train_step", spy)
    return seen


def test_ema_off_leaves_the_checkpoint_as_it_was(root, tmp_path):
    summary = train(_cfg(root, "train.max_steps=2"), tmp_path / "off", progress=False,
                    evaluate_fn=no_eval, keep_model=True)
    state = load_checkpoint(tmp_path / "off")
    assert "ema" not in state and "train_model" not in state
    assert _same(state["model"], summary["model"].state_dict())


def test_ema_on_saves_and_evaluates_the_average(root, tmp_path, monkeypatch):
    steps, decay = 3, 0.5
    seen = _record_weights(monkeypatch)
    evaluated = []

    def spy_eval(model, cfg, max_frames):
        evaluated.append({k: v.detach().clone() for k, v in model.state_dict().items()})
        return {}
    cfg = _cfg(root, f"train.max_steps={steps}", f"train.ema_decay={decay}",
               "train.eval_at_end=true")
    summary = train(cfg, tmp_path / "on", progress=False, evaluate_fn=spy_eval, keep_model=True)
    expected = {k: v.double() for k, v in seen[0].items()}
    for n, weights in enumerate(seen[1:], start=1):
        d = ema_factor(decay, n)
        for k, v in weights.items():
            expected[k] = d * expected[k] + (1 - d) * v.double() if v.is_floating_point() \
                else v.double()
    state = load_checkpoint(tmp_path / "on")
    assert state["ema"] == {"decay": decay, "updates": steps}
    assert _same(state["train_model"], seen[-1])
    assert not _same(state["model"], seen[-1], exact=False)
    assert _same({k: v.double() for k, v in state["model"].items()}, expected, exact=False)
    assert _same(evaluated[-1], state["model"]) and _same(summary["model"].state_dict(),
                                                          state["model"])
    # averaging does not change the training itself
    plain = train(_cfg(root, f"train.max_steps={steps}"), tmp_path / "plain", progress=False,
                  evaluate_fn=no_eval, keep_model=True)["model"]
    assert _same(state["train_model"], plain.state_dict())


def test_resume_continues_the_average_exactly(root, tmp_path):
    over = ["train.ema_decay=0.6", "train.scheduler=constant"]
    train(_cfg(root, "train.max_steps=4", *over), tmp_path / "ref", progress=False,
          evaluate_fn=no_eval)
    train(_cfg(root, "train.max_steps=2", *over), tmp_path / "two", progress=False,
          evaluate_fn=no_eval)
    train(_cfg(root, "train.max_steps=4", *over), tmp_path / "two", resume=True,
          progress=False, evaluate_fn=no_eval)
    ref, res = load_checkpoint(tmp_path / "ref"), load_checkpoint(tmp_path / "two")
    assert res["ema"] == ref["ema"] == {"decay": 0.6, "updates": 4}
    assert _same(res["model"], ref["model"]) and _same(res["train_model"], ref["train_model"])


# -- training-time modality dropout ---------------------------------------------------------------
def test_modality_dropout_never_drops_every_modality_and_is_reproducible(root):
    def ds(p, sensors="C+L+R5", seed=3, droppable=None):
        return GroundingDataset(root, "train", sensors=sensors, train=True, seed=seed,
                                modality_dropout=p, droppable=droppable)
    a, b = ds(0.5), ds(0.5)
    draws = [a.dropped_modality(i) for i in range(400)]
    assert draws == [b.dropped_modality(i) for i in range(400)]
    assert set(draws) <= {None, "camera", "lidar", "radar"}
    assert 0.4 < sum(d is not None for d in draws) / 400 < 0.6
    assert {"camera", "lidar", "radar"} <= set(draws)
    a.set_epoch(1)
    assert [a.dropped_modality(i) for i in range(400)] != draws
    assert all(ds(1.0, "L").dropped_modality(i) is None for i in range(50))   # one modality
    assert {ds(1.0, "C+L", droppable=("camera",)).dropped_modality(i) for i in range(50)} \
        == {"camera"}
    assert droppable_modalities(load_config("tiny", ["model.sensors=C+L"]).model) == ("camera",)
    assert droppable_modalities(load_config("tiny", ["model.sensors=L+R5"]).model) == \
        ("lidar", "radar")
    # the flip and the subsample are drawn as without dropout; the sample names its loss
    plain, dropped = ds(0.0)[5], ds(1.0)[5]
    assert "dropped" not in plain and dropped["dropped"] in ("camera", "lidar", "radar")
    assert torch.equal(plain["lidar"], dropped["lidar"]) and plain["prompt"] == dropped["prompt"]
    batch = collate([plain, dropped])
    assert batch["dropped"] == [None, dropped["dropped"]]
    assert "dropped" not in collate([plain, plain])


def test_a_sample_drop_is_the_inference_drop_of_that_sample(root):
    cfg = load_config("tiny", [f"data.root={root}"])
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    ds = GroundingDataset(root, "val", sensors=cfg.model.sensors, image_scale=0.5)
    s0, s1 = ds[0], ds[1]
    for m in ("radar", "camera", "lidar"):
        batch = collate([s0, s1])
        batch["dropped"] = [None, m]
        with torch.no_grad():
            both = model(batch)
            alone0 = model(collate([s0]))
            alone1 = model(collate([s1]), drop=(m,))
        for key in ("logits", "boxes"):
            assert torch.allclose(both[key][:, 0], alone0[key][:, 0], atol=1e-5), (m, key)
            assert torch.allclose(both[key][:, 1], alone1[key][:, 0], atol=1e-5), (m, key)
        assert both["extras"]["gates"][1, model.modalities.index(m)] == 0
    with pytest.raises(ValueError, match="removes every present modality of samples"):
        sample_keep(("lidar",), ("lidar",), ["lidar"])
    with pytest.raises(ValueError, match="names \\['sonar'\\]"):
        sample_keep(("lidar", "radar"), ("lidar", "radar"), ["sonar"])


# -- SPMA's Top-K warm-up -------------------------------------------------------------------------
def _gate_grads(spma, present=("camera", "lidar", "radar")):
    g = torch.Generator().manual_seed(1)
    outs = {m: torch.randn(1, 4, 16, generator=g) for m in present}
    text = SimpleNamespace(tokens=torch.randn(1, 3, 16, generator=g),
                           pad_mask=torch.zeros(1, 3, dtype=torch.bool),
                           global_=torch.randn(1, 16, generator=g))
    spma.zero_grad()
    out, info = spma(outs, text, torch.randn(1, 4, 16, generator=g))
    out.square().sum().backward()
    return spma.eta_g[-1].weight.grad.abs().sum(1), info["gates"]   # per modality's logit


@pytest.mark.parametrize("mode", ["exclude", "literal"])
def test_topk_warm_up_gives_every_modality_a_gradient(mode):
    torch.manual_seed(0)
    spma = build_fusion("spma", ("camera", "lidar", "radar"), 16, 4, 32, 0.0, topk=1,
                        topk_mode=mode).train()
    grads, gates = _gate_grads(spma)
    assert (grads == 0).sum() >= 1            # after the warm-up: Top-K locks a modality out
    set_topk_warmup(spma, step=0, warmup_steps=5)
    grads, gates = _gate_grads(spma)
    assert bool((grads > 0).all()) and bool((gates > 0).all())
    spma.eval()                                # evaluation applies the Top-K all the same
    _, gates = _gate_grads(spma)
    assert int((gates > 0).sum()) == (1 if mode == "exclude" else 3)
    set_topk_warmup(spma.train(), step=5, warmup_steps=5)
    assert (_gate_grads(spma)[0] == 0).sum() >= 1


def test_straight_through_topk_has_exclude_weights_and_dense_gradients():
    torch.manual_seed(0)
    st = build_fusion("spma", ("camera", "lidar", "radar"), 16, 4, 32, 0.0, topk=1,
                      topk_mode="straight_through").train()
    ex = build_fusion("spma", ("camera", "lidar", "radar"), 16, 4, 32, 0.0, topk=1).train()
    ex.load_state_dict(st.state_dict())
    grads, gates = _gate_grads(st)
    grads_ex, gates_ex = _gate_grads(ex)
    assert torch.equal(gates, gates_ex) and int((gates > 0).sum()) == 1
    assert bool((grads > 0).all()) and (grads_ex == 0).sum() >= 1


# -- gates by cue set in the report ---------------------------------------------------------------
def test_gates_by_cue_means_per_cue_set():
    f = SimpleNamespace
    recs = [{"frame": f(cues=["lidar"]), "gates": np.array([0.2, 0.8])},
            {"frame": f(cues=["lidar"]), "gates": np.array([0.4, 0.6])},
            {"frame": f(cues=["camera", "lidar"]), "gates": np.array([1.0, 0.0])},
            {"frame": f(cues=[]), "gates": np.array([0.5, 0.5])},
            {"frame": f(cues=None), "gates": np.array([0.0, 1.0])}]
    table = gates_by_cue(recs, ("camera", "lidar"))
    assert list(table) == ["L", "C+L", "none", "all"]
    assert table["L"] == pytest.approx({"camera": 0.3, "lidar": 0.7})
    assert table["C+L"] == {"camera": 1.0, "lidar": 0.0}
    assert table["all"] == pytest.approx({"camera": 2.1 / 5, "lidar": 2.9 / 5})
    assert gates_by_cue([{"frame": f(cues=["lidar"]), "gates": None}], ("lidar",)) is None


def test_training_with_every_option_and_the_report_of_gates(root, tmp_path):
    cfg = _cfg(root, "train.max_steps=3", "train.modality_dropout=0.5", "train.ema_decay=0.9",
               "model.topk_warmup_steps=2", "model.topk=1")
    train(cfg, tmp_path / "run", progress=False, evaluate_fn=no_eval)
    rep = evaluate_checkpoint(tmp_path / "run", out_dir=tmp_path / "eval", progress=False)
    table = rep["gates_by_cue"]
    assert set(table) == {"L", "R", "L+R", "none", "all"}   # the cue sets of the 4 val frames
    for v in table.values():
        assert set(v) == {"camera", "lidar", "radar"} and sum(v.values()) == pytest.approx(1)
    saved = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert saved["gates_by_cue"] == table
    assert "Fusion gates by required cue set" in (tmp_path / "eval" / "report.md").read_text()
    cfg = _cfg(root, "train.max_steps=1", "model.fusion=sum")
    train(cfg, tmp_path / "sum", progress=False, evaluate_fn=no_eval)
    assert evaluate_checkpoint(tmp_path / "sum", out_dir=tmp_path / "eval_sum",
                               progress=False)["gates_by_cue"] is None


# -- the split check ------------------------------------------------------------------------------
def _write_labels(path: Path, rows, with_score: bool = False) -> None:
    """rows: (class, 2D box height px, camera x, camera z) each; ``with_score``: the score
    column (1), as ``label_all`` has it."""
    n = len(rows)
    loc = np.array([[x, 1.5, z] for _, _, x, z in rows], float)
    rot = np.zeros(n)
    labels = Labels(name=np.array([r[0] for r in rows], dtype=object), truncated=np.zeros(n),
                    occluded=np.zeros(n, np.int64), alpha=alpha_from_rot(rot, loc),
                    bbox=np.array([[10.0, 10.0, 30.0, 10.0 + h] for _, h, _, _ in rows]),
                    dims_hwl=np.tile([1.6, 1.8, 4.0], (n, 1)), loc=loc, rot=rot,
                    score=np.ones(n))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_labels(labels, with_score=with_score))


def test_split_check_counts_the_valid_boxes_and_names_the_capped(tmp_path, capsys):
    r = make_tiny_root(tmp_path / "root", n_train=2, n_val=2)
    lab = r / "lidar" / "training" / "label_2"
    # val: 45 cars in the corridor, 3 pedestrians outside it, 2 pedestrians too short (40 px
    # rule: a box of exactly 40 px is ignored), no cyclist
    _write_labels(lab / "00002.txt", [("Car", 60.0, 0.0, 10.0)] * 30
                  + [("Pedestrian", 41.0, 8.0, 10.0)] * 3)
    _write_labels(lab / "00003.txt", [("Car", 45.0, 1.0, 20.0)] * 15
                  + [("Pedestrian", 40.0, 0.0, 10.0), ("Pedestrian", 20.0, 0.0, 10.0)])
    check = valid_boxes(r)
    val = check["val"]
    assert (val["frames"], val["labelled"]) == (2, 2)
    assert val["EAA"] == {"Car": 45, "Pedestrian": 3, "Cyclist": 0}
    assert val["DCA"] == {"Car": 45, "Pedestrian": 0, "Cyclist": 0}
    assert val["capped"] == ["EAA Pedestrian", "EAA Cyclist", "DCA Pedestrian", "DCA Cyclist"]
    assert val["max_mAP_3d_R11"]["EAA"] == pytest.approx((100 + 100 / 11 + 0) / 3)
    text = format_valid_boxes(check, 40.0)
    assert "val    2 frames: Car 45 / 45, Pedestrian 3 / 0, Cyclist 0 / 0; EAA capped: " \
           "Pedestrian, Cyclist (EAA mAP at most 36.4 R11); DCA capped: Pedestrian, Cyclist" \
           in text
    from t2s.cli import main
    assert main(["info", str(r)]) == 0
    assert "EAA capped: Pedestrian, Cyclist" in capsys.readouterr().out
    _write_labels(lab / "00002.txt", [("Car", 60.0, 0.0, 10.0)] * 41
                  + [("Pedestrian", 50.0, 0.0, 10.0)] * 41 + [("Cyclist", 50.0, 0.0, 10.0)] * 41)
    val = valid_boxes(r)["val"]
    assert val["capped"] == [] and "EAA not capped" in format_valid_boxes({"val": val})



def test_prompt_blind_ceiling_is_the_perfect_map_without_distractors_and_falls_with_them(tmp_path):
    """Every object of a frame given as a prediction of score 1: with no unreferred objects
    that is a perfect detector (the split's max mAP); 45 unreferred cars beside 45 referred
    ones give every recall a precision of 45 / 90, so Car AP 50 and EAA mAP 50 / 3 (no
    pedestrian or cyclist ground truth: AP 0)."""
    r = make_tiny_root(tmp_path / "root", n_train=2, n_val=2)
    lab, every = r / "lidar" / "training" / "label_2", r / "lidar" / "training" / "label_all"
    referred = {"00002": [("Car", 60.0, 0.0, 10.0)] * 30, "00003": [("Car", 45.0, 1.0, 20.0)] * 15}
    for fid in ("00000", "00001"):
        _write_labels(every / f"{fid}.txt", [], with_score=True)
    for fid, rows in referred.items():
        _write_labels(lab / f"{fid}.txt", rows)
        _write_labels(every / f"{fid}.txt", rows, with_score=True)
    val = valid_boxes(r)["val"]
    assert val["prompt_blind_mAP_3d_R11"]["EAA"] == pytest.approx(val["max_mAP_3d_R11"]["EAA"])
    assert val["max_mAP_3d_R11"]["EAA"] == pytest.approx(100 / 3)
    # the distractors: as many cars again, far from the referred ones (no overlap)
    _write_labels(every / "00002.txt", referred["00002"] + [("Car", 60.0, 6.0, 30.0)] * 30,
                  with_score=True)
    _write_labels(every / "00003.txt", referred["00003"] + [("Car", 45.0, -6.0, 40.0)] * 15,
                  with_score=True)
    check = valid_boxes(r)
    assert check["val"]["prompt_blind_mAP_3d_R11"]["EAA"] == pytest.approx(50 / 3)
    assert "prompt-blind ceiling (every object found, the prompt ignored): EAA 16.7" \
        in format_valid_boxes(check)
    (every / "00003.txt").unlink()          # a root without label_all for every frame: none
    assert "prompt_blind_mAP_3d_R11" not in valid_boxes(r)["val"]

# -- claims.py ------------------------------------------------------------------------------------
def _claims():
    return load_benchmark("claims")


def test_claims_writes_each_run_at_once_and_a_rerun_skips_the_finished(root, tmp_path):
    claims = _claims()
    results = tmp_path / "claims.json"
    argv = ["--root", str(root), "--steps", "2", "--seeds", "0", "1", "--preset", "tiny",
            "--out", str(tmp_path / "runs"), "--results", str(results)]
    calls, in_file = [], {"n": 0}

    def fake(arm, seed, args):
        # every run finished before this one is already in the file
        assert len(json.loads(results.read_text())["runs"]) == in_file["n"]
        in_file["n"] += 1
        calls.append((arm, seed))
        base = {"tsformer": 30, "mafs_sum": 20, "lrps_sum": 25, "mafs_spma": 22,
                "text_free": 1, "L": 10, "L+R5": 15}[arm]
        v = base + seed + 0.5 * (arm == "tsformer") * seed
        return {m: v for m in claims.METRICS} | {"steps": args.steps, "train_time_s": 1.0,
                                                 "wall_s": {"train_process": 2.0}}
    out = claims.run_all(claims.parse_args(argv), runner=fake)
    assert len(calls) == 14 and len(set(calls)) == 14     # 7 configurations x 2 seeds
    saved = json.loads(results.read_text())
    assert saved["protocol"]["steps"] == 2 and saved["protocol"]["seeds"] == [0, 1]
    assert saved["protocol"]["num_gt"]["EAA"] == {"Car": 0, "Pedestrian": 0, "Cyclist": 0}
    arm = saved["arms"]["tsformer"]
    assert arm["seeds"] == [0, 1] and arm["EAA_mAP"] == [30, 31.5] and arm["steps"] == 2
    assert "model.sampler=lrps" in arm["config"] and "train.max_steps=2" in arm["config"]
    assert saved["arms"]["C+L+R5"]["EAA_mAP"] == arm["EAA_mAP"]
    assert set(saved["paired"]) == {"tsformer - mafs_sum", "lrps_sum - mafs_sum",
                                    "mafs_spma - mafs_sum", "L+R5 - L", "C+L+R5 - L+R5",
                                    "tsformer - mafs_spma", "tsformer - text_free"}
    assert saved["paired"]["tsformer - text_free"]["mean"] == pytest.approx(29.25)
    d = saved["paired"]["tsformer - mafs_sum"]
    assert d["mean"] == pytest.approx(10.25) and len(d["ci95"]) == 2
    assert set(saved["paired_needs_radar"]) == set(saved["paired"])
    assert out["goals"][1]["met"] is True and out["goals"][2]["met"] is True
    calls.clear()
    claims.run_all(claims.parse_args(argv), runner=fake)
    assert calls == []
    saved["runs"].pop("L/seed1")
    results.write_text(json.dumps(saved))
    in_file["n"] = 13
    claims.run_all(claims.parse_args(argv), runner=fake)
    assert calls == [("L", 1)]
    with pytest.raises(SystemExit, match="holds runs with steps 2, not 3"):
        claims.run_all(claims.parse_args([*argv[:3], "3", *argv[4:]]), runner=fake)


def test_two_claims_runs_on_one_results_file_keep_each_others_runs(root, tmp_path):
    """A second claims.py started while the first trains: it skips the run being trained
    there (its run lock), trains the others, and neither overwrites the other's records."""
    claims = _claims()
    results = tmp_path / "claims.json"
    base = ["--root", str(root), "--steps", "2", "--seeds", "0", "--preset", "tiny",
            "--out", str(tmp_path / "runs"), "--results", str(results)]
    calls = []

    def rec(v):
        return {m: v for m in claims.METRICS} | {"steps": 2, "train_time_s": 1.0,
                                                 "wall_s": {"train_process": 2.0}}

    def second(arm, seed, args):
        calls.append(("second", arm))
        return rec(10.0)

    def first(arm, seed, args):
        calls.append(("first", arm))
        if arm == "tsformer":        # the other command starts while this one trains tsformer
            claims.run_all(claims.parse_args([*base, "--arms", "tsformer", "L", "mafs_sum"]),
                           runner=second)
        return rec(30.0)

    claims.run_all(claims.parse_args([*base, "--arms", "tsformer", "mafs_sum"]), runner=first)
    assert calls == [("first", "tsformer"), ("second", "L"), ("second", "mafs_sum")]
    saved = json.loads(results.read_text())
    assert {k: v["EAA_mAP"] for k, v in saved["runs"].items()} == {
        "tsformer/seed0": 30.0, "L/seed0": 10.0, "mafs_sum/seed0": 10.0}
    assert saved["protocol"]["wall_s"] == 6.0
    assert saved["arms"]["L"]["EAA_mAP"] == [10.0]


@pytest.mark.slow
def test_claims_end_to_end_at_a_tiny_size(root, tmp_path):
    claims = _claims()
    argv = ["--root", str(root), "--steps", "2", "--seeds", "0", "1", "--preset", "tiny",
            "--arms", "tsformer", "mafs_sum", "--threads", "1", "--warmup-steps", "0",
            "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "claims.json")]
    assert claims.main(argv) == 0
    saved = json.loads((tmp_path / "claims.json").read_text())
    assert saved["arms"]["tsformer"]["seeds"] == [0, 1]
    assert all(math.isfinite(v) for v in saved["arms"]["mafs_sum"]["EAA_mAP"])
    assert saved["runs"]["tsformer/seed1"]["steps"] == 2
    assert "tsformer - mafs_sum" in saved["paired"]


def test_claims_camera_arms_write_the_camera_comparison(root, tmp_path):
    """--camera adds C / C_scratch / C+L+R5_scratch after the claims' arms; camera.json holds
    both cameras' numbers per seed, the paired differences and the goals; the C arms' own
    query initialisation (learned) comes after the shared heatmap one, --override last."""
    claims = _claims()
    argv = ["--root", str(root), "--steps", "2", "--seeds", "0", "1", "2", "--preset", "tiny",
            "--arms", "tsformer", "L+R5", "--camera", "--override", "train.lr=1e-4",
            "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "claims.json"),
            "--camera-results", str(tmp_path / "camera.json")]
    args = claims.parse_args(argv)
    assert args.arms == ["tsformer", "L+R5", "C", "C_scratch", "C+L+R5_scratch"]
    ov = claims.run_overrides("C_scratch", 0, args)
    assert ov.index("model.query_init=learned") > ov.index("model.query_init=heatmap")
    assert ov.index("train.lr=1e-4") > ov.index("model.camera_pretrained=none")
    calls = []

    def fake(arm, seed, a):
        calls.append((arm, seed))
        v = {"tsformer": 30, "L+R5": 20, "C": 5, "C_scratch": 1, "C+L+R5_scratch": 26}[arm]
        v += seed * (1 + 0.1 * (arm == "C"))
        return {m: v for m in claims.METRICS} | {"steps": 2, "train_time_s": 4.0}
    claims.run_all(args, runner=fake)
    assert calls[:6] == [(a, s) for s in (0, 1, 2) for a in ("tsformer", "L+R5")]
    assert sorted(calls[6:]) == sorted((a, s) for s in (0, 1, 2)
                                       for a in ("C", "C_scratch", "C+L+R5_scratch"))
    cam = json.loads((tmp_path / "camera.json").read_text())
    assert cam["pretrained"]["C"] == [5, 6.1, 7.2] and cam["scratch"]["C"] == [1, 2, 3]
    assert cam["pretrained"]["C+L+R5"] == [30, 31, 32]
    assert cam["pretrained"]["colour_Acc@0.25"] == [30, 31, 32]
    assert cam["pretrained"]["steps_per_s"] == {"C": 0.5, "C+L+R5": 0.5}
    assert cam["scratch"]["steps_per_s_by_cpu"]["C"] == {"CPU not recorded": 0.5}
    d = cam["paired"]["EAA_mAP"]["C - C_scratch"]
    assert d["mean"] == pytest.approx(4.1) and d["ci95"][0] > 0
    assert cam["paired"]["Acc@0.25_needs_C"]["C+L+R5 - L+R5"]["mean"] == pytest.approx(10)
    assert [g["met"] for g in cam["goals"]] == [True, True]
    assert "model.camera_pretrained=none" in cam["configs"]["C_scratch"]
    # the RESULTS.md tables from the files (python benchmarks/claims.py --report ...)
    table = claims.markdown(json.loads((tmp_path / "claims.json").read_text()), cam)
    assert "| tsformer | 0, 1, 2 | 31.0 ± 1.0 [28.5, 33.5] |" in table
    assert "| C+L+R5 - L+R5 | +10.0 [+10.0, +10.0] n 3: separated (+) |" in table
    assert "| pretrained | 6.1 ± 1.1 [3.4, 8.8] | 31.0 ± 1.0 [28.5, 33.5] |" in table
    assert "| L+R5 - L | - |" in table                  # L never ran
    assert "different ones" not in table                # the fake runs name no CPU
    runs = {"a/seed0": {"cpu": "CPU X"}, "a/seed1": {"cpu": "CPU Y"}, "b/seed0": {}}
    note = " ".join(claims.rate_note(runs))
    assert "CPU X: a/seed0; CPU Y: a/seed1; CPU not recorded: b/seed0." in note
    assert claims.rate_note({"a/seed0": {"cpu": "CPU X"}, "b/seed0": {"cpu": "CPU X"}}) == []
    mixed = json.loads((tmp_path / "claims.json").read_text())
    mixed["runs"]["tsformer/seed0"]["train_time_s"] = 1.0
    mixed["runs"]["tsformer/seed0"]["cpu"] = "CPU X"
    table = claims.markdown(mixed, claims.camera_summary(mixed))
    assert "| 2.00 (CPU X) / 0.50 (CPU not recorded) |" in table        # rate per CPU
    # the camera table: C's rate, then C+L+R5's (= tsformer's), each naming its CPUs
    assert "| 0.50 (CPU not recorded) | 2.00 (CPU X) / 0.50 (CPU not recorded) |" in table
    assert claims._short_cpu("Intel(R) Xeon(R) Processor @ 2.60GHz") == "Intel Xeon"
    assert claims._short_cpu("AMD EPYC") == "AMD EPYC"
    # without a camera arm no camera file is written
    plain = claims.parse_args([a for a in argv if a != "--camera"][:-1] + [
        str(tmp_path / "none.json")] + ["--results", str(tmp_path / "plain.json")])
    assert plain.arms == ["tsformer", "L+R5"]
    claims.run_all(plain, runner=fake)
    assert (tmp_path / "plain.json").exists() and not (tmp_path / "none.json").exists()


def test_claims_main_table_arms_and_file(root, tmp_path):
    """--main-table adds every system per sensor set; baselines train from their presets;
    the TSFormer / FUTR3D rows other arms train are aliases; main_table.json holds per system
    and row the EAA / DCA mAP and mAOS per seed and TSFormer's paired difference to the row's
    strongest baseline."""
    claims = _claims()
    argv = ["--root", str(root), "--steps", "2", "--seeds", "0", "1", "--preset", "tiny",
            "--arms", "tsformer", "mafs_sum", "--main-table",
            "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "claims.json"),
            "--main-table-results", str(tmp_path / "main.json"),
            "--camera-results", str(tmp_path / "camera.json")]
    args = claims.parse_args(argv)
    assert "CenterPoint@R5" in args.arms and "TSFormer@C+L+R5" in args.arms
    assert claims.preset_of("CenterPoint@R5", args) == "configs/baselines/centerpoint.yaml"
    assert claims.preset_of("TSFormer@R5", args) == "tiny"
    for name, preset in claims.ARM_PRESETS.items():            # every preset exists and loads
        cfg = load_config(str(REPO / preset), claims.arm_overrides(name, args))
        assert cfg.model.sensors == name.split("@")[1], name
    calls = []

    def fake(arm, seed, a):
        calls.append(arm)
        v = 40.0 if arm.startswith(("TSFormer", "tsformer")) else 30.0 if "@" in arm else 35.0
        return {m: v + seed for m in claims.METRICS} | {"steps": 2, "train_time_s": 1.0}
    claims.run_all(args, runner=fake)
    trained = set(calls)
    assert "TSFormer@C+L+R5" not in trained and "FUTR3D@C+L+R5" not in trained   # aliases
    assert {"tsformer", "mafs_sum", "C", "L", "L+R5", "BEVFusion@C+R5", "TPCNet@L"} <= trained
    table = json.loads((tmp_path / "main.json").read_text())
    assert table["TSFormer"]["C+L+R5"]["EAA_mAP"] == [40.0, 41.0]
    assert table["FUTR3D"]["C+L+R5"]["EAA_mAP"] == [35.0, 36.0]
    assert table["BEVFusion"]["C+R5"]["EAA_mAOS"] == [30.0, 31.0]
    assert table["paired"]["C+L+R5"]["strongest_baseline"] == "FUTR3D"
    assert table["paired"]["C+L+R5"]["mean"] == pytest.approx(5.0)
    assert table["paired"]["R5"]["mean"] == pytest.approx(10.0)
    assert table["paper"]["TSFormer@C+L+R5"]["EAA_mAP"] == 51.0
    assert table["goals"][0]["met"] is True
    # FUTR3D@C+L+R5 (35, 36) against the best L-only system, TSFormer@L (the L arm: 35, 36)
    assert table["goals"][2]["value"]["vs"] == "TSFormer@L"
    assert table["goals"][2]["value"]["mean"] == pytest.approx(0.0)
    assert table["goals"][2]["met"] is True
    text = "\n".join(claims.main_table_markdown(table))
    assert "| L | Ges3ViG | not built |" in text and "| R5 | CenterPoint | 30.5 ± 0.7" in text
    full = claims.markdown(json.loads((tmp_path / "claims.json").read_text()), None, table)
    assert "Main table:" in full and "| C+L+R5 | FUTR3D | 35.5 ± 0.7" in full
    # the val split's prompt-blind ceiling goes with every table (this root has no label_all)
    assert table["protocol"]["prompt_blind"] is None and "Prompt-blind" not in full
    table["protocol"]["prompt_blind"] = {"EAA": 13.4, "DCA": 13.1}
    assert "the prompt ignored): EAA mAP 13.4, DCA mAP 13.1" in \
        "\n".join(claims.main_table_markdown(table))


def test_claims_main_table_goal_settled_by_one_row_behind():
    """'TSFormer ahead in every row' is not met as soon as one row's interval is at or below 0,
    even while another row has too few seeds for an interval; with every measured row ahead
    and one row short of seeds it is not yet measured."""
    claims = _claims()

    def results(r5_ours):
        runs = {}
        for seed in (0, 1, 2):
            runs[f"TSFormer@R5/seed{seed}"] = {"EAA_mAP": r5_ours + seed + 0.1 * seed ** 2}
            runs[f"CenterPoint@R5/seed{seed}"] = {"EAA_mAP": 10.0 + seed}
            runs[f"C/seed{seed}"] = {"EAA_mAP": 5.0 + seed}
        runs["BEVFormer@C/seed0"] = {"EAA_mAP": 1.0}                 # one seed: no interval
        for r in runs.values():
            r.update({m: r["EAA_mAP"] for m in claims.METRICS})
        return {"protocol": {"steps": 2, "seeds": [0, 1, 2], "preset": "tiny", "root": "r"},
                "runs": runs}
    behind = claims.main_table_summary(results(4.0))
    assert behind["paired"]["R5"]["ci95"][1] < 0 and behind["paired"]["C"]["ci95"] is None
    assert behind["goals"][0]["met"] is False
    ahead = claims.main_table_summary(results(20.0))
    assert ahead["paired"]["R5"]["ci95"][0] > 0
    assert ahead["goals"][0]["met"] is None


def test_claims_rerun_fills_a_missing_maos_and_keeps_the_first_records(root, tmp_path):
    """--rerun trains recorded runs again into OUT/rerun and the reruns' file; the first
    records and every claim stay as they were; the main table takes only a missing EAA mAOS
    from the reruns, says which seeds, and lists rerun against first EAA mAP by seed."""
    claims = _claims()
    paths = ["--out", str(tmp_path / "runs"), "--results", str(tmp_path / "claims.json"),
             "--main-table-results", str(tmp_path / "main.json"),
             "--camera-results", str(tmp_path / "camera.json")]
    base = ["--root", str(root), "--steps", "2", "--seeds", "0", "1", "--preset", "tiny", *paths]

    def first(arm, seed, a):
        rec = {m: 10.0 + seed for m in claims.METRICS} | {"steps": 2, "train_time_s": 1.0}
        if arm == "L":                                 # recorded before mAOS was
            rec["EAA_mAOS"] = None
        if arm == "L+R5" and seed == 1:
            rec["EAA_mAOS"] = None
        return rec
    claims.run_all(claims.parse_args([*base, "--arms", "L", "L+R5", "TPCNet@L"]), runner=first)
    before = json.loads((tmp_path / "claims.json").read_text())
    assert json.loads((tmp_path / "main.json").read_text())["TSFormer"]["L"]["EAA_mAOS"] == \
        [None, None]
    outs = []

    def again(arm, seed, a):
        outs.append((arm, seed, a.out))
        return {m: 12.0 + 3 * seed for m in claims.METRICS} | {
            "EAA_mAOS": 7.0 + seed, "steps": 2, "train_time_s": 2.0, "cpu": "CPU Y"}
    args = claims.parse_args([*base, "--rerun", "--arms", "TSFormer@L", "TSFormer@L+R5"])
    assert claims.rerun_all(args, runner=again) == 0
    assert sorted(outs) == [(a, s, str(tmp_path / "runs" / "rerun")) for a in ("L", "L+R5")
                            for s in (0, 1)]
    after = json.loads((tmp_path / "claims.json").read_text())
    assert after["runs"] == before["runs"] and after["paired"] == before["paired"]
    reruns = json.loads((tmp_path / "claims_reruns.json").read_text())
    assert sorted(reruns["runs"]) == ["L+R5/seed0", "L+R5/seed1", "L/seed0", "L/seed1"]
    table = json.loads((tmp_path / "main.json").read_text())
    assert table["TSFormer"]["L"]["EAA_mAP"] == [10.0, 11.0]            # the first runs'
    assert table["TSFormer"]["L"]["EAA_mAOS"] == [7.0, 8.0]
    assert table["TSFormer"]["L"]["EAA_mAOS_from"] == ["rerun", "rerun"]
    assert table["TSFormer"]["L+R5"]["EAA_mAOS"] == [10.0, 8.0]         # seed 0 its own
    assert table["TSFormer"]["L+R5"]["EAA_mAOS_from"] == ["run", "rerun"]
    assert "EAA_mAOS_from" not in table["TPCNet"]["L"]
    r = table["reruns"]["TSFormer@L"]
    assert r["EAA_mAP_first"] == [10.0, 11.0] and r["EAA_mAP_rerun"] == [12.0, 15.0]
    assert r["rerun - first"]["mean"] == pytest.approx(3.0) and r["rerun - first"]["n"] == 2
    assert set(table["reruns"]) == {"TSFormer@L", "TSFormer@L+R5"}
    text = "\n".join(claims.main_table_markdown(table))
    assert "| L | TSFormer | 10.5 ± 0.7" in text and "(seeds 0, 1 from reruns)" in text
    assert "(seed 1 from rerun)" in text
    assert "| TSFormer@L | 0, 1 | 10.0, 11.0 | 12.0, 15.0 | 7.0, 8.0 | +3.0 [" in text
    assert "| CPU not recorded / CPU Y |" in text
    # a second --rerun finds nothing to do; a normal run keeps the reruns in the main table
    outs.clear()
    claims.rerun_all(args, runner=again)
    assert outs == []
    claims.run_all(claims.parse_args([*base, "--arms", "L"]), runner=first)
    assert json.loads((tmp_path / "main.json").read_text())["TSFormer"]["L"]["EAA_mAOS"] == \
        [7.0, 8.0]
    # reruns of another protocol (another step budget) stay out of the main table
    other = json.loads((tmp_path / "claims_reruns.json").read_text())
    other["protocol"]["steps"] = 3
    (tmp_path / "claims_reruns.json").write_text(json.dumps(other))
    claims.run_all(claims.parse_args([*base, "--arms", "L"]), runner=first)
    table = json.loads((tmp_path / "main.json").read_text())
    assert table["TSFormer"]["L"]["EAA_mAOS"] == [None, None] and "reruns" not in table
    assert claims.reruns_path_of(Path("r/budget.json")) == Path("r/budget_reruns.json")
    # only recorded runs rerun, and --rerun names its arms
    with pytest.raises(SystemExit, match=r"has no record of TSP3D@L/seed0, TSP3D@L/seed1"):
        claims.rerun_all(claims.parse_args([*base, "--rerun", "--arms", "TSP3D@L"]),
                         runner=again)
    with pytest.raises(SystemExit):
        claims.parse_args([*base, "--rerun"])


def test_claims_a_failed_run_does_not_stop_the_others(root, tmp_path):
    claims = _claims()
    argv = ["--root", str(root), "--steps", "2", "--seeds", "0", "1", "--preset", "tiny",
            "--arms", "tsformer", "mafs_sum", "--jobs", "2",
            "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "claims.json"),
            "--camera-results", str(tmp_path / "camera.json"),
            "--main-table-results", str(tmp_path / "main.json")]

    def fake(arm, seed, a):
        if (arm, seed) == ("mafs_sum", 0):
            raise SystemExit(f"error: {arm}/seed{seed}: holds a checkpoint of another run")
        return {m: 1.0 for m in claims.METRICS} | {"steps": 2, "train_time_s": 1.0}
    with pytest.raises(SystemExit, match=r"1 of 4 runs failed .*\n  mafs_sum/seed0: error: "
                                         r"mafs_sum/seed0: holds a checkpoint"):
        claims.run_all(claims.parse_args(argv), runner=fake)
    saved = json.loads((tmp_path / "claims.json").read_text())
    assert sorted(saved["runs"]) == ["mafs_sum/seed1", "tsformer/seed0", "tsformer/seed1"]
