"""The training log reader (resumed iterations kept once) and the training-curve picture drawn from it."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from beverse.train_log import main as train_log_main
from beverse.train_log import read_log, write_log
from viewers.figures import main as figures_main
from viewers.training_curves import (DEFAULT_PANELS, DISTILL_PANEL, Panel, PanelGeometry, nice_ticks, panels_for,
                                     running_mean, training_figure)

HEADER = 52  # rows above the panels (title + legend)


def _write_rows(path, rows, tail: str = ""):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)


def test_read_log_keeps_the_last_row_of_each_iteration_in_order(tmp_path):
    first, resumed = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    # the first run logged 10..40 and saved at 20; the resumed run logs 30, 40 again, then 50
    _write_rows(first, [{"iteration": i, "loss": 1.0} for i in (10, 20, 30, 40)])
    _write_rows(resumed, [{"iteration": i, "loss": 2.0} for i in (30, 40, 50)], tail='{"iteration": 60, "lo')
    rows = read_log(first, resumed)
    assert [(r["iteration"], r["loss"]) for r in rows] == [(10, 1.0), (20, 1.0), (30, 2.0), (40, 2.0), (50, 2.0)]
    merged = tmp_path / "m.jsonl"
    write_log(rows, merged)
    assert read_log(merged) == rows


def test_read_log_names_a_bad_line(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"iteration": 10}\nnot json\n{"iteration": 30}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: not JSON"):
        read_log(bad)
    bad.write_text('{"iteration": 10}\n{"iter": 20}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: .*integer 'iteration'"):
        read_log(bad)


def test_merge_cli_writes_the_merged_log(tmp_path, capsys):
    a, b, out = tmp_path / "a.jsonl", tmp_path / "b.jsonl", tmp_path / "out.jsonl"
    _write_rows(a, [{"iteration": 10, "loss": 3.0}, {"iteration": 20, "loss": 3.0}])
    _write_rows(b, [{"iteration": 20, "loss": 4.0}])
    assert train_log_main([str(a), str(b), "--out", str(out)]) == 0
    assert [json.loads(x)["loss"] for x in out.read_text().splitlines()] == [3.0, 4.0]
    assert "2 rows, iterations 10-20" in capsys.readouterr().out


def test_nice_ticks_and_running_mean_by_hand():
    assert nice_ticks(0.13, 0.87) == [0.2, 0.4, 0.6, 0.8]  # raw step 0.185 -> 0.2
    assert nice_ticks(0, 10_000) == [0, 2500, 5000, 7500, 10_000]  # raw step 2500 -> 2.5 x 10^3
    assert nice_ticks(3.2, 3.2) == [3.2]
    np.testing.assert_allclose(running_mean(np.array([1.0, 2, 3, 4, 5]), 3), [1.5, 2, 3, 4, 4.5])
    np.testing.assert_allclose(running_mean(np.array([1.0, 5]), 1), [1, 5])


def _near(img: np.ndarray, row: float, col: float, colour, radius: int = 2, tol: int = 40) -> bool:
    r, c = int(round(row)), int(round(col))
    patch = img[r - radius:r + radius + 1, c - radius:c + radius + 1].astype(int)
    return bool((np.abs(patch - np.array(colour)).max(-1) <= tol).any())


def test_the_curve_is_drawn_where_its_values_are():
    g = PanelGeometry()
    # loss rises linearly 10 -> 20 over iterations 10..1000; the map key is never logged
    rows = [{"iteration": i, "loss": 10 + 10 * (i - 10) / 990, "lr": 1e-3} for i in range(10, 1001, 10)]
    panels = (Panel("loss", "total loss", (200, 30, 30)), Panel("map_sum", "map", (30, 30, 200)))
    img = training_figure(rows, total_iters=2000, panels=panels, smooth=1, columns=2, geometry=g)
    assert img.shape == (HEADER + g.height, 2 * g.width, 3) and img.dtype == np.uint8
    # the y range is [10, 20] padded by 6 % of its span on both sides; x spans 0..2000
    y0, y1 = 10 - 0.6, 20 + 0.6
    for it in (100, 500, 900):
        value = 10 + 10 * (it - 10) / 990
        assert _near(img, HEADER + float(g.y_px(value, y0, y1)), float(g.x_px(it, 0, 2000)), (200, 30, 30)), it
    # nothing drawn past the last logged iteration (the schedule's second half is empty), no blue anywhere
    right = img[HEADER + g.top + 2:HEADER + g.height - g.bottom - 2, int(g.x_px(1100, 0, 2000)):g.width - g.right - 2]
    assert not (np.abs(right.astype(int) - [200, 30, 30]).max(-1) <= 40).any()
    second = img[HEADER:, g.width:]
    assert not (np.abs(second.astype(int) - [30, 30, 200]).max(-1) <= 40).any()


def test_figures_cli_draws_a_log_and_refuses_a_bad_one(tmp_path, capsys):
    log, out = tmp_path / "log.jsonl", tmp_path / "curves.png"
    _write_rows(log, [{"iteration": i, **{p.key: 1.0 + 1 / i for p in DEFAULT_PANELS}} for i in range(10, 310, 10)])
    assert figures_main(["training", "--log", str(log), "--total", "1000", "--mark", "100=switch",
                         "--out", str(out)]) == 0
    pic = cv2.imread(str(out))
    assert pic is not None and pic.shape[0] > 300 and pic.shape[1] == 4 * PanelGeometry().width
    log.write_text('{"iteration": 1}\n{broken\n{"iteration": 2}\n')
    assert figures_main(["training", "--log", str(log), "--out", str(tmp_path / "x.png")]) == 2
    assert "log.jsonl:2: not JSON" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(SystemExit):
        figures_main(["training", "--log", str(log), "--mark", "oops", "--out", str(out)])


def test_a_distillation_run_shows_its_distillation_loss_in_the_depth_slot():
    """A log with ``distill_sum`` and no depth loss: the fourth panel plots the distillation loss (its colour is
    drawn there); a log with the depth loss keeps the depth panel; a log with neither keeps the defaults."""
    g = PanelGeometry()
    rows = [{"iteration": i, "loss": 20.0 - i / 100, "distill_sum": 0.5 + i / 1000} for i in range(10, 1001, 10)]
    assert panels_for(rows)[3] == DISTILL_PANEL and len(panels_for(rows)) == len(DEFAULT_PANELS)
    assert panels_for([{**r, "depth.loss_depth": 1.0} for r in rows]) == DEFAULT_PANELS
    assert panels_for([{"iteration": 10, "loss": 1.0}]) == DEFAULT_PANELS
    img = training_figure(rows, total_iters=1000, smooth=1, geometry=g)
    fourth = img[HEADER:HEADER + g.height, 3 * g.width:4 * g.width]
    assert (np.abs(fourth.astype(int) - list(DISTILL_PANEL.colour)).max(-1) <= 30).sum() > 100
    no_distill = training_figure([{k: v for k, v in r.items() if k != "distill_sum"} for r in rows],
                                 total_iters=1000, smooth=1, geometry=g)
    fourth = no_distill[HEADER:HEADER + g.height, 3 * g.width:4 * g.width]
    assert (np.abs(fourth.astype(int) - list(DISTILL_PANEL.colour)).max(-1) <= 30).sum() == 0
