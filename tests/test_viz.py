"""Notebook figures: dataset statistics, ablation tables, heatmaps, 3D view, explorer callbacks."""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2s.viz import plots

# ---------------------------------------------------------------- dataset statistics


def test_cue_labels_and_distribution():
    assert plots.cue_label(("radar", "lidar")) == "LiDAR+radar"
    assert plots.cue_label(["lidar"]) == "LiDAR only"
    assert plots.cue_label(("camera", "radar", "lidar")) == "camera+LiDAR+radar"
    assert plots.cue_label(None) == "unknown"
    with pytest.raises(ValueError, match="unknown cue"):
        plots.cue_label(("sonar",))
    d = plots.cue_distribution([("lidar",), ("lidar",), ("camera", "lidar"), None])
    assert d == {"LiDAR only": 50.0, "camera+LiDAR": 25.0, "unknown": 25.0}
    assert list(d) == ["LiDAR only", "camera+LiDAR", "unknown"]  # the paper's order


def test_prompt_words_lengths_and_frequencies():
    prompts = ["The red car 12.5 m ahead", "a red pedestrian walking", "", "red car"]
    s = plots.prompt_length_stats(prompts)
    assert s["lengths"] == [6, 4, 2] and s["mean"] == 4.0 and s["median"] == 4.0
    assert plots.word_frequencies(prompts, top=2) == [("red", 3), ("car", 2)]
    assert plots.prompt_length_stats([])["mean"] is None


def test_bev_histogram_puts_objects_in_the_right_cell():
    h = plots.bev_histograms({"Car": [[10.5, -3.0], [10.9, -3.5], [50.0, 25.0]]},
                             bev_range=(0, 51.2, -25.6, 25.6), cell=2.0)["Car"]
    # 26 cells of 51.2 / 26 = 1.97 m per axis; x 10.5 and 10.9 -> column 5, y -3.0 and -3.5
    # -> row 11 ((y + 25.6) / 1.97 = 11.5 and 11.2); the corner point lands in the last cell
    assert h.shape == (26, 26) and h.sum() == 3
    assert h[11, 5] == 2 and h[25, 25] == 1


def test_dataset_figures_on_real_frames(vod_example, tmp_path):
    rec = plots.dataset_records(vod_example, radar="R1")
    assert rec["frames"] == 2 and len(rec["classes"]) == sum(len(v) for v in
                                                             rec["xy_by_class"].values())
    for fig in (plots.plot_objects_per_class(rec["classes"]),
                plots.plot_bev_heatmaps(rec["xy_by_class"]),
                plots.plot_prompt_lengths(plots.prompt_length_stats(rec["prompts"])),
                plots.plot_cue_distribution(plots.cue_distribution(rec["cues"]))):
        fig.savefig(tmp_path / "f.png")
        assert (tmp_path / "f.png").stat().st_size > 1000


def test_loss_series_from_a_train_log(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text('{"event": "start", "step": 0}\n'
                   '{"event": "train", "step": 1, "lr": 0.1, "total": 3.0, "l1": 1.0, "num_targets": 3}\n'
                   '{"event": "eval", "step": 1, "EAA": 0.0}\n'
                   '{"event": "train", "step": 2, "lr": 0.1, "total": 2.0, "l1": 0.5}\n')
    s = plots.loss_series(plots.read_train_log(log))
    assert s == {"total": ([1, 2], [3.0, 2.0]), "l1": ([1, 2], [1.0, 0.5])}
    log.write_text('{"event": "train"\n')
    with pytest.raises(ValueError, match="log.jsonl:1: not JSON"):
        plots.read_train_log(log)

# ---------------------------------------------------------------- ablation tables


def _row(run, status="ok", **kw):
    base = {"run": run, "status": status, "EAA.mAP": 1.0, "EAA.mAOS": 2.0, "DCA.mAP": 3.0,
            "DCA.mAOS": 4.0}
    base.update(kw)
    return base


def test_lrps_spma_table_in_paper_layout():
    res = {"table": "lrps_spma", "rows": [
        _row("a", sampler="lrps", fusion="spma", **{"EAA.mAP": 51.0}),
        _row("b", sampler="mafs", fusion="sum", **{"EAA.mAP": 43.2}),
        _row("c", sampler="lrps", fusion="sum", **{"EAA.mAP": 47.5}),
        _row("d", "failed", sampler="mafs", fusion="spma")]}
    head, body = plots.paper_table(res)
    assert head == ["LRPS", "SPMA", "EAA.mAP", "EAA.mAOS", "DCA.mAP", "DCA.mAOS"]
    # the paper's row order: xx, check-x, x-check, check-check; failed runs show '-'
    assert [b[:3] for b in body] == [["no", "no", 43.2], ["yes", "no", 47.5],
                                     ["no", "yes", None], ["yes", "yes", 51.0]]
    md = plots.table_markdown(head, body, "T4")
    assert "| no | yes | - | - | - | - |" in md and "| yes | yes | 51.000 |" in md


def test_sampler_fusion_and_internal_tables_name_rows_like_the_paper():
    res = {"rows": [_row("x", sampler="lrps"), _row("y", sampler="detr3d"),
                    _row("z", sampler="mafs")]}
    assert [b[0] for b in plots.paper_table(res, "samplers")[1]] == [
        "DETR3D Sampler", "MAFS", "LRPS (Ours)"]
    res = {"rows": [_row("s", fusion="spma"), _row("g", fusion="gmu"), _row("u", fusion="sum")]}
    assert [b[0] for b in plots.paper_table(res, "fusions")[1]] == [
        "Sum Fusion", "GMU", "SPMA (Ours)"]
    res = {"rows": [_row("1", gate="uniform", topk=2, text_ca=True),
                    _row("2", gate="sample", topk=0, text_ca=True),
                    _row("3", gate="sample", topk=2, text_ca=False),
                    _row("4", gate="sample", topk=1, text_ca=True)]}
    assert [b[0] for b in plots.paper_table(res, "spma_internals")[1]] == [
        "w/o modality gate (uniform weights)", "Soft gating only (Top-K disabled)",
        "w/o Text CA", "Top-K selection, K=1"]
    res = {"rows": [_row("a", sampler="lrps:fixed_temperature"), _row("b", sampler="lrps")]}
    assert plots.paper_table(res, "lrps_internals")[1][0][0] == "Fixed temperature (tau_m = 1)"
    with pytest.raises(ValueError, match="unknown table"):
        plots.paper_table(res, "table99")


def test_sensor_table_and_dropout_deltas():
    res = {"rows": [_row("t", sensors="C+L+R5", text_encoder="none",
                         **{"EAA.Car": 0.5, "dropout.w/o camera.EAA.mAP": 0.25,
                            "dropout.w/o camera.DCA.mAP": 2.0})]}
    head, body = plots.paper_table(res, "sensors")
    assert body[0][:3] == ["C+L+R5", "No Text", 0.5] and head[2] == "EAA.Car"
    head, body = plots.paper_table(res, "dropout")
    assert body == [["t", "all", 1.0, 0.0, 3.0, 0.0], ["t", "w/o camera", 0.25, -0.75, 2.0, -1.0]]
    plots.plot_dropout(head, body)


def test_cue_gains_and_latency_plot():
    rows = [_row("full", sampler="lrps", fusion="spma", latency_ms=12.0,
                 **{"by_cue.LiDAR only.mAP": 5.0, "by_cue.radar only.mAP": 2.0}),
            _row("base", sampler="mafs", fusion="sum", latency_ms=10.0,
                 **{"by_cue.LiDAR only.mAP": 4.0, "by_cue.radar only.mAP": 3.0})]
    g = plots.cue_gains(rows, {"sampler": "lrps", "fusion": "spma"},
                        {"sampler": "mafs", "fusion": "sum"})
    assert g == {"LiDAR only": 1.0, "radar only": -1.0}
    with pytest.raises(ValueError, match="no finished run"):
        plots.cue_gains(rows, {"sampler": "detr3d"}, {"sampler": "mafs"})
    with pytest.raises(ValueError, match="2 finished runs"):
        plots.cue_gains(rows, {"status": "ok"}, {"sampler": "mafs"})
    fig = plots.plot_accuracy_latency(rows)
    assert len(fig.axes[0].collections) == 2

# ---------------------------------------------------------------- heatmaps


def test_camera_to_bev_samples_the_projected_cell():
    torch = pytest.importorskip("torch")
    from t2s.viz.heatmaps import camera_to_bev
    # camera looking along LiDAR +x: cam x = -y, cam y = -z, cam z = x; f = 10, c = (10, 10)
    K = np.array([[10, 0, 10, 0], [0, 10, 10, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    R = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
    l2i = torch.tensor(K @ R, dtype=torch.float32)
    feat = torch.zeros(1, 20, 20)
    feat[0, 9:11, 9:11] = 1.0                      # the image centre
    pc = (0, -10, -1, 20, 10, 1)                   # z middle = 0 -> projects to row 10
    out = camera_to_bev(feat, l2i, (20, 20), pc, (4, 4))   # cells 5 m
    # cell centres x 2.5 .. 17.5, y -7.5 .. 7.5. Cell (y -2.5, x 17.5) projects to
    # u = 10 + 25 / 17.5 = 11.43, v = 10: bilinear weight of pixel 10 (centre 10.5) = 1 / 14
    assert out.shape == (1, 4, 4)
    assert out[0, 1, 3].item() == pytest.approx(1 / 14, abs=1e-4)
    assert out[0, 2, 3].item() == pytest.approx(1 / 14, abs=1e-4)   # mirror cell, y = +2.5
    assert out[0, 0, 0] == 0 and out[0, 3, 0] == 0  # y = -+7.5, x = 2.5: u = 40 / -20, outside


def test_gates_by_prompt_type_averages_per_group():
    from t2s.viz.heatmaps import gates_by_prompt_type
    g = gates_by_prompt_type([[0.2, 0.8, 0.0], [0.4, 0.6, 0.0], [0.0, 0.5, 0.5]],
                             [("lidar",), ("lidar",), ("lidar", "radar")],
                             ("camera", "lidar", "radar"))
    assert g["LiDAR only"] == pytest.approx({"camera": 0.3, "lidar": 0.7, "radar": 0.0})
    assert g["LiDAR+radar"]["radar"] == 0.5


def test_sampling_points_in_metres():
    torch = pytest.importorskip("torch")
    from t2s.viz.heatmaps import sampling_points
    loc = torch.zeros(1, 2, 1, 1, 2, 2)
    loc[0, 1, 0, 0, 0] = torch.tensor([0.5, 0.5])
    loc[0, 1, 0, 0, 1] = torch.tensor([1.0, 0.0])
    w = torch.tensor([0.25, 0.75]).view(1, 1, 1, 1, 2).expand(1, 2, 1, 1, 2)
    out = {"extras": {"sampling": {"lidar": {"locations": loc, "weights": w}}}}
    xy, ww = sampling_points(out, "lidar", np.array([1]), (0, -25.6, -3, 51.2, 25.6, 2))
    assert np.allclose(xy, [[25.6, 0.0], [51.2, -25.6]]) and np.allclose(ww, [0.25, 0.75])
    with pytest.raises(ValueError, match="no sampling locations for 'radar'"):
        sampling_points(out, "radar", [0], (0, -25.6, -3, 51.2, 25.6, 2))

# ---------------------------------------------------------------- 3D view


def test_box_lineset_and_plotly_figure():
    pytest.importorskip("open3d")
    from t2s.viz.scene3d import box_lineset, point_cloud, to_plotly, velocity_colours
    ls = box_lineset(np.array([[10, 0, 0, 4, 2, 1.5, 0.3], [5, 5, 0, 1, 1, 2, 0.0]]))
    assert len(ls.lines) == 24 and len(ls.points) == 16
    radar = np.zeros((3, 7))
    radar[:, 5] = [-5.0, 0.0, 5.0]
    geoms = {"LiDAR": point_cloud(np.random.default_rng(0).normal(size=(500, 4)), max_points=100),
             "radar": point_cloud(radar, velocity_colours(radar)), "gt": ls}
    fig = to_plotly(geoms)
    assert [t.mode for t in fig.data] == ["markers", "markers", "lines"]
    assert len(fig.data[0].x) == 100
    assert list(fig.data[1].marker.color) == [-1.0, 0.0, 1.0]   # signed velocity colours
    x = np.array(fig.data[2].x, dtype=float)
    assert len(x) == 72 and np.isnan(x[2::3]).all()             # 24 segments, NaN-separated

# ---------------------------------------------------------------- explorer (real frames)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, vod_example):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from t2s.config import load_config
    from t2s.engine.checkpoint import save_checkpoint
    from t2s.models.tsformer import build_model
    torch.manual_seed(0)
    cfg = load_config("tiny", [f"data.root={vod_example}", "model.sensors=C+L+R5"])
    model = build_model(cfg.model)
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint"
    save_checkpoint(path, model=model, config=cfg.to_dict())
    return path


def test_explorer_callbacks_headless(vod_example, tiny_checkpoint):
    pytest.importorskip("ipywidgets")
    from t2s.viz.explorer import NO_MODEL, Explorer, build_explorer
    from t2s.workbench import predictors
    ex = Explorer(vod_example, predictors({"tiny": str(tiny_checkpoint)}), radar="R1")
    w = build_explorer(ex, display_figures=False)
    frame_w, prompt_w, ckpt_w, sensors_w = w.children[:4]
    r = w.result
    assert r["frame"].frame_id == "00549" and r["prompt"] is None  # the example has no prompts
    assert set(r["gates"]) == {"camera", "lidar", "radar"}
    assert math.isclose(sum(r["gates"].values()), 1.0, rel_tol=1e-5)
    assert r["sampling"] is not None and r["figure_model"] is not None
    prompt_w.value = "the cyclist on the left"
    assert w.result["prompt"] == "the cyclist on the left"
    sensors_w.value = "L"
    assert w.result["gates"]["camera"] == 0.0 and w.result["gates"]["radar"] == 0.0
    assert "dropped camera+radar" in w.result["message"]
    frame_w.value = "01047"
    ckpt_w.value = NO_MODEL
    r = w.result
    assert r["frame"].frame_id == "01047" and r["detections"] is None and r["gates"] is None
    names = [t.name.split(" (")[0] for t in r["figure_3d"].data]
    assert names == ["LiDAR", "ground truth"]   # sensors 'L': no radar cloud


def test_bev_responses_fuse_with_the_gates(vod_example, tiny_checkpoint):
    from t2s.viz.heatmaps import bev_responses
    from t2s.workbench import frame_batch, load_run, predict
    model, cfg = load_run(tiny_checkpoint)
    ex_root = __import__("t2s.data.vod", fromlist=["VoDRoot"]).VoDRoot(vod_example, radar="R1")
    batch = frame_batch(ex_root.frame("00549"), cfg)
    resp = bev_responses(model, batch)
    out, _ = predict(model, cfg, batch)
    g = out["extras"]["gates"][0].numpy()
    mods = list(model.modalities)
    fused = sum(g[mods.index(m)] * resp[m] for m in mods)
    assert np.allclose(resp["fused"], fused, atol=1e-6)
    assert all(resp[m].min() >= 0 and resp[m].shape == resp["lidar"].shape for m in mods)


def test_predicted_boxes_are_drawn_in_image_and_bev(vod_example):
    """The explorer's 2D figure adds one red outline per predicted box to the BEV and the
    12 projected edges of each box in front of the camera to the image."""
    from t2s.viz.explorer import Explorer
    ex = Explorer(vod_example, {}, radar="R1")
    frame = ex.root.frame("00549")
    pred = frame.boxes[:2]
    fig = ex._figure_2d(frame, ("camera", "lidar", "radar"), pred)
    ax_cam, ax_bev = fig.axes[0], fig.axes[1]
    red_patches = [p for p in ax_bev.patches if p.get_edgecolor()[:3] == (0.8392156862745098,
                                                                         0.15294117647058825,
                                                                         0.1568627450980392)]
    assert len(red_patches) == 2
    red_lines = [ln for ln in ax_cam.lines if ln.get_color() == "#d62728"]
    assert len(red_lines) == 24
