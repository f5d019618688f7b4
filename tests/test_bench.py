"""Smoke runs of the benchmarks (``beverse bench <name> --quick --json``): one JSON object with the documented keys,
and the compared implementations agree to float tolerance. Timings are never asserted (noisy shared machine)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def run_bench(*args: str, timeout: float = 300.0) -> dict:
    # one thread, passive OpenMP waiting: 2 spinning OpenMP threads on 2 cores shared with other processes are up to
    # 20x slower (bench/README.md)
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.run([sys.executable, "-m", "beverse", "bench", *args, "--quick", "--json", "--threads", "1"],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [l for l in proc.stdout.splitlines() if l.strip()]
    assert len(lines) == 1, f"expected exactly one JSON line on stdout, got {len(lines)}: {proc.stdout[:500]}"
    return json.loads(lines[0])


def test_bench_pool_quick():
    res = run_bench("pool")
    assert res["bench"] == "pool"
    for key in ("speedup_vs_cumsum", "max_abs_diff", "max_abs_diff_all", "shapes", "machine"):
        assert key in res
    assert res["speedup_vs_cumsum"] > 0
    assert res["max_abs_diff"] < 1e-5  # ours vs the float64 reference
    for shape in res["shapes"]:
        assert set(shape["forward"]) == {"ours", "cumsum", "cumsum_ranks_given", "naive"}
        assert set(shape["forward_backward"]) == {"ours", "ours_new_rig", "cumsum", "naive"}
        assert shape["plan_reused"]
        for v in shape["forward"].values():
            assert v["max_abs_diff"] < 1e-4 * max(1.0, shape["ref_max_abs"])
        for v in shape["forward_backward"].values():
            assert v["max_abs_diff"] < 1e-4
            assert v["grad_depth_max_abs_diff"] < 1e-4
            assert v["grad_context_max_abs_diff"] < 1e-4


def test_bench_future_quick():
    res = run_bench("future")
    assert res["bench"] == "future"
    assert "memory_ratio_iterflow_vs_fiery" in res and "time_ratio_iterflow_vs_fiery" in res
    variants = {r["variant"] for r in res["results"]}
    assert variants == {"iterative_flow", "fiery"}
    for r in res["results"]:
        assert all(math.isfinite(x) for x in [r["loss_first"], *r["losses"]])
        assert r["gflop_step"] > 0 and r["params"] > 0
    if all(r["hwm_reset"] for r in res["results"]):
        assert res["memory_ratio_iterflow_vs_fiery"] > 0


def test_bench_e2e_quick():
    res = run_bench("e2e", "--config", "nano", "--device", "auto")
    assert res["bench"] == "e2e"
    assert res["results"][0]["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    for key in ("frame_s", "streaming_speedup", "redecode_fraction", "goals"):
        assert key in res
    r = res["results"][0]
    assert r["images_recompute_all"] == 18 and r["images_streaming"] == 6
    for stage in ("image_encoder", "view_transformer", "temporal"):
        assert stage in r["stages"]
    for task in ("map", "3dod", "motion"):
        assert f"{task}_decoder" in r["stages"] and task in r["redecode_s"]
    assert r["gflops"]["total"] > r["gflops_streaming"] > 0
    checks = r["checks"]
    assert checks["streaming_vs_recompute_present_bev"] < 1e-5
    assert checks["streaming_vs_recompute_outputs"] < 1e-4
    assert checks["redecode_max_abs_diff"] < 1e-5
    ref = r["reference"]  # the reference module forwards, same run and inputs
    assert ref["streaming_s"]["median"] > 0 and set(ref["redecode_s"]) == {"map", "3dod", "motion"}
    assert ref["max_abs_diff_vs_fused"]["present_bev"] < 1e-4 and ref["max_abs_diff_vs_fused"]["outputs"] < 1e-4
    assert ref["max_abs_outputs"] > 0


def test_bench_train_quick():
    res = run_bench("train", "--config", "nano")
    assert res["bench"] == "train" and res["batch_size"] == 2 and not res["past_grad"]
    for key in ("fp32_step_s", "bf16_step_s", "fp32_contiguous_step_s"):
        assert res[key]["median"] > 0
    assert res["bf16_step_speedup"] == pytest.approx(res["fp32_step_s"]["median"] / res["bf16_step_s"]["median"])
    assert res["channels_last_step_speedup"] == pytest.approx(
        res["fp32_contiguous_step_s"]["median"] / res["fp32_step_s"]["median"])
    assert isinstance(res["cpu_bf16"], bool)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_bench_e2e_cuda_without_cuda_is_one_error_line():
    proc = subprocess.run([sys.executable, "-m", "beverse", "bench", "e2e", "--quick", "--device", "cuda"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("error: --device cuda") and "CUDA is not available" in proc.stderr


def test_bench_viewer_quick():
    proc_res = run_bench("viewer") if _viewers_present() else None
    if proc_res is None:
        pytest.skip("viewers/ modules not present")
    res = proc_res
    assert res["bench"] == "viewer"
    d = res["loads"]["default"]
    assert d["counts"]["cameras"] == 6 and d["counts"]["points"] > 0 and d["counts"]["bev_images"] > 0
    assert d["viser"]["client_received_all"] and d["viser"]["bytes_per_frame"] > 0
    assert d["rerun"]["bytes_per_frame"] > 0
    for key in ("build_frame_ms", "viser_push_ms", "rerun_log_ms"):
        assert res[key] > 0


def _viewers_present() -> bool:
    return all((ROOT / "viewers" / f).is_file() for f in ("frame_builder.py", "viser_scene.py", "rerun_log.py"))


def test_bench_studio_quick():
    """The user-action benchmark on sample_data: the documented medians, and each action sent only what it changed."""
    res = run_bench("studio", "--config", "nano", "--device", "cpu", timeout=600.0)
    assert res["bench"] == "studio" and res["device"] == "cpu"
    for key in ("grid_change_ms", "sample_step_ms", "display_toggle_ms", "probe_ms"):
        assert res[key] > 0, key
    assert res["sample_step_cold_ms"] > 0 and res["prefetch"] and res["prefetch_dwell_ms"] is not None
    assert res["grid_change_vs_sample_step"] == pytest.approx(res["grid_change_ms"] / res["sample_step_cold_ms"])
    assert res["grid_change_vs_prefetched_step"] == pytest.approx(res["grid_change_ms"] / res["sample_step_ms"])
    by_action = {a["action"]: a for a in res["actions"]}
    assert by_action["map x range"]["sent"] == ["/bev/map_pred"]  # the map layer's node, nothing else
    gt_sent = by_action["map shows gt"]["sent"]  # first shown: created once (and its legend, where there is one)
    assert gt_sent[0] == "/bev/map_gt" and set(gt_sent) <= {"/bev/map_gt", "legend"}, gt_sent
    assert "cameras" in by_action["sample 1"]["sent"] and "points" in by_action["sample 1"]["sent"]
    assert all(not a["sent"] or a["kind"] != "display_toggle" or a["sent"][0].startswith("/bev/")
               for a in res["actions"])
    work = res["work"]
    # every keyframe encodes its own 6 images once (prefetched or not): sample 0, 1 (prefetched), 2 (prefetched
    # while the user looked at 1, maybe stopped half-way) and the cold step to 3
    assert work["images_encoded"] == 6 * work["bev_frames_computed"] and work["bev_frames_computed"] in (3, 4)
    assert work["prefetches"] >= 1
    assert work["decoder_runs"]["map"] >= 4 and work["decoder_runs"]["motion"] >= 3
    assert res["rerun"]["errors"] == [] and res["rerun"]["recordings_opened"] == 1 and res["rerun"]["parts"] == 3
    assert res["rerun"]["prepared_hits"] >= 1, "the prefetched keyframe's rerun pieces were built ahead"
    # CPU shares: a cold step's model work ran on the model worker, its post-processing on the frame helper
    step = res["cpu_ms_by_thread"]["sample_step_cold"]
    assert step.get("beverse-model_0", 0) > 0 and step.get("beverse-frame_0", 0) > 0, step
    assert all(a["cpu_ms"] >= 0 for a in res["actions"]) and res["cpu_ms"]["sample_step"] > 0


def test_thread_cpu_names_the_thread_that_burned_it():
    import threading
    import time

    from bench.studio import cpu_delta, thread_cpu

    spun, release = threading.Event(), threading.Event()

    def spin() -> None:
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.3:
            pass
        spun.set()
        release.wait(60)  # stay alive until read: an ended thread leaves /proc/self/task

    before = thread_cpu()
    t = threading.Thread(target=spin, name="cpu-burner")
    t.start()
    assert spun.wait(60)
    after = thread_cpu()
    release.set()
    t.join()
    used = cpu_delta(after, before)
    assert used.get("cpu-burner", 0.0) >= 280.0, used  # its 300 ms of CPU, to the 10 ms tick


def test_bench_boxes_quick():
    """Counts of shown boxes per keyframe: the de-duplicated ones are a subset of the raw ones, jumps recomputed."""
    res = run_bench("boxes", "--scene", "scene-0103", timeout=600.0)
    assert res["bench"] == "boxes" and res["scene"] == "scene-0103" and len(res["keyframes"]) == 2
    for row in res["keyframes"]:
        assert 0 <= row["deduplicated"] <= row["raw"] and row["gt"] > 0
    raw = [r["raw"] for r in res["keyframes"]]
    assert res["raw"]["max_jump"] == abs(raw[1] - raw[0]) and res["raw"]["mean"] == pytest.approx(sum(raw) / 2)
    for kind in ("raw", "deduplicated"):
        assert res["on_ego"][kind] == sum(r[f"{kind}_on_ego"] for r in res["keyframes"])
        assert res["over_ego"][kind] == sum(r[f"{kind}_over_ego"] for r in res["keyframes"]) <= res["on_ego"][kind]
    assert all(0 <= r["deduplicated_on_ego"] <= r["deduplicated"] for r in res["keyframes"])
    v = res["velocity"]
    assert v["matched_moving"] >= 0
    if v["matched_moving"]:
        assert v["gt_speed_median"] > 1.0 and 0.0 <= v["share_predicted_moving"] <= 1.0
    h = res["heading"]
    assert h["matched"] > 0 and sum(c["matched"] for c in h["by_class"].values()) == h["matched"]
    assert 0.0 <= h["error_deg_median"] <= 180.0 and h["share_right"] + h["share_turned_around"] <= 1.0
    assert "traffic_cone" not in h["by_class"]


def _boxes_args(*argv: str):
    """``beverse bench boxes`` arguments parsed by the bench's own parser (for in-process runs)."""
    import argparse

    from bench.cli import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["boxes", *argv])


def test_bench_boxes_no_temporal_asks_the_pipeline_for_the_temporal_off_frames(monkeypatch):
    """``--no-temporal`` is the studio's switch: every keyframe is requested with temporal fusion off."""
    from bench import boxes
    from viewers.pipeline import FramePipeline

    requests = []
    frame = FramePipeline.frame

    def recording(self, token, request, *a, **kw):
        requests.append(request)
        return frame(self, token, request, *a, **kw)

    monkeypatch.setattr(FramePipeline, "frame", recording)
    res = boxes.run(_boxes_args("--quick", "--scene", "scene-0103", "--no-temporal"))
    assert res["temporal"] is False and len(res["keyframes"]) == 2
    assert [r.temporal for r in requests] == [False, False] and all(r.align for r in requests)


def test_bench_boxes_mirror_mirrors_the_inputs_and_their_gt():
    from bench import boxes

    argv = ["--quick", "--scene", "scene-0103", "--no-temporal"]
    plain, mirrored = (boxes.run(_boxes_args(*argv, *extra)) for extra in ([], ["--mirror", "y"]))
    assert plain["mirror"] == "none" and mirrored["mirror"] == "y"
    assert [r["gt"] for r in mirrored["keyframes"]] == [r["gt"] for r in plain["keyframes"]]  # GT mirrored, kept
    assert "mirrored (y -> -y)" in boxes.render(mirrored)


def test_velocity_pairs_match_moving_gt_to_the_best_shown_box_of_its_class():
    from bench.boxes import velocity_pairs
    from viewers.frame import Boxes

    def boxes(rows, labels, scores=None):  # rows: (x, y, vx, vy)
        b9 = np.array([[x, y, 0, 4, 2, 1.5, 0, vx, vy] for x, y, vx, vy in rows], float).reshape(-1, 9)
        return Boxes.from_bottom_boxes(b9, np.asarray(labels), None if scores is None else np.asarray(scores, float))

    gt = boxes([(0, 0, 3, 4), (10, 0, 0.5, 0), (20, 0, 2, 0), (30, 0, 0, -2)], [0, 0, 0, 8])
    pred = boxes([(0.5, 0, 0, 1), (1.0, 0, 6, 8),  # two near the 5 m/s car: the higher score (6, 8) wins
                  (10, 0, 9, 9),                   # near a GT at 0.5 m/s: not moving, not counted
                  (23, 0, 2, 0),                   # 3 m from the 2 m/s car: too far
                  (30, 1, 1.2, -0.9),              # the 2 m/s pedestrian (class 8): 1.5 m/s, cosine 1.8 / 3
                  (30, 0, 5, 0)],                  # a car on the pedestrian: other class
                 [0, 0, 0, 0, 8, 0], [0.5, 0.9, 0.9, 0.9, 0.4, 0.2])
    pairs = velocity_pairs(pred, gt, 0.3)
    assert [p[:3] for p in pairs] == [(5.0, 10.0, 0), (2.0, pytest.approx(1.5), 8)]
    assert [p[3] for p in pairs] == [pytest.approx(1.0), pytest.approx(0.6)]
    assert [p[:3] for p in velocity_pairs(pred, gt, 0.45)] == [(5.0, 10.0, 0)]  # the pedestrian's box: below 0.45


def test_heading_pairs_wrap_the_yaw_error_and_skip_classes_without_orientation():
    from bench.boxes import heading_pairs
    from beverse.config import CLASS_NAMES
    from viewers.frame import Boxes

    car, barrier, cone = (CLASS_NAMES.index(n) for n in ("car", "barrier", "traffic_cone"))

    def boxes(rows, labels, scores=None):  # rows: (x, y, yaw in degrees)
        b9 = np.array([[x, y, 0, 4, 2, 1.5, np.radians(yaw), 0, 0] for x, y, yaw in rows], float).reshape(-1, 9)
        return Boxes.from_bottom_boxes(b9, np.asarray(labels), None if scores is None else np.asarray(scores, float))

    gt = boxes([(0, 0, 170), (10, 0, 10), (20, 0, 0), (30, 0, 0), (40, 0, 0)], [car, car, barrier, cone, car])
    pred = boxes([(0.5, 0, -170),   # 20 deg across the +-180 seam
                  (1.0, 0, 90),     # lower score than the box above: not the match
                  (10, 1, -170),    # 180 deg: turned around
                  (20, 0, 175),     # a barrier: modulo 180, 5 deg
                  (30, 0, 90),      # a cone: no orientation, not counted
                  (42.5, 0, 0)],    # 2.5 m from the last car: too far
                 [car, car, car, barrier, cone, car], [0.9, 0.5, 0.8, 0.7, 0.9, 0.9])
    pairs = heading_pairs(pred, gt, 0.3)
    assert [lab for _, lab in pairs] == [car, car, barrier]
    assert [e for e, _ in pairs] == [pytest.approx(20.0, abs=1e-4), pytest.approx(180.0, abs=1e-4),
                                     pytest.approx(5.0, abs=1e-4)]
    assert [e for e, _ in heading_pairs(pred, gt, 0.85)] == [pytest.approx(20.0, abs=1e-4)]


def test_heading_summary_counts_right_and_turned_around_per_class():
    from bench.boxes import _headings

    h = _headings([(10.0, 0), (175.0, 0), (90.0, 0), (5.0, 9)])
    assert h["matched"] == 4 and h["share_right"] == 0.5 and h["share_turned_around"] == 0.25
    assert h["error_deg_median"] == pytest.approx(50.0)
    assert h["by_class"]["car"] == {"matched": 3, "error_deg_median": 90.0, "share_right": pytest.approx(1 / 3),
                                    "share_turned_around": pytest.approx(1 / 3)}
    assert _headings([]) == {"matched": 0}


def test_velocity_summary_takes_the_direction_over_the_boxes_predicted_moving():
    from bench.boxes import _velocities

    pairs = [(5.0, 10.0, 0, 1.0), (2.0, 1.5, 8, 0.6), (3.0, 0.0, 0, 0.0), (4.0, 0.2, 0, -1.0)]
    v = _velocities(pairs)
    assert v["matched_moving"] == 4 and v["share_predicted_moving"] == 0.5
    assert v["direction_cosine_median"] == pytest.approx(0.8)  # the two slower than 0.5 m/s do not count
    assert v["by_class"]["car"]["direction_cosine_median"] == 1.0
    assert _velocities([(3.0, 0.0, 0, 0.0)])["direction_cosine_median"] is None


def test_on_ego_counts_the_boxes_over_the_drawn_ego_car():
    """The drawn car spans x in [-1.0, 3.6] m, y in [-0.95, 0.95] m (viewers.ego_car)."""
    from bench.boxes import ego_footprint, on_ego
    from viewers.frame import Boxes

    assert np.allclose(ego_footprint(), [1.3, 0.0, 4.6, 1.9, 0.0])
    rows = [(0, 0, 4, 2, 0.0),       # on the car
            (5.5, 0, 4, 2, 0.0),     # 3.5 m ahead of the origin: rear edge 3.5 < 3.6, touches the bonnet
            (6.0, 0, 4, 2, 0.0),     # rear edge at 4.0: clear
            (1.3, 2.0, 11, 2.5, 0.0),  # a bus alongside: its near edge at y = 0.75 < 0.95, overlaps
            (1.3, 3.0, 11, 2.5, 0.0),  # the next lane: near edge 1.75, clear
            (1.3, 3.0, 11, 2.5, 0.6)]  # the same bus turned by 0.6 rad reaches across
    b9 = np.array([[x, y, 0, lx, ly, 1.5, yaw, 0, 0] for x, y, lx, ly, yaw in rows], float)
    boxes = Boxes.from_bottom_boxes(b9, np.zeros(len(rows), np.int64), np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.2]))
    assert on_ego(boxes, 0.3) == 3
    assert on_ego(boxes, 0.1) == 4
    assert on_ego(boxes, 0.95) == 0
    # overlap areas: the bonnet touch 0.1 x 1.9 = 0.19 m^2, the bus alongside 4.6 x 0.2 = 0.92 m^2
    assert on_ego(boxes, 0.3, 0.18) == 3 and on_ego(boxes, 0.3, 0.2) == 2 and on_ego(boxes, 0.3, 0.93) == 1


def test_rotated_intersection_of_hand_made_boxes():
    from beverse.postprocess.detection import rotated_intersection_pairs, rotated_iou_pairs
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0]])
    b = torch.tensor([[1.0, 1.0, 2.0, 2.0, 0.0],          # a 1 x 1 corner
                      [0.0, 0.0, 2.0, 2.0, math.pi / 4],  # turned 45 deg: a regular octagon, 8 (sqrt 2 - 1)
                      [3.0, 0.0, 2.0, 2.0, 0.0]])         # apart
    torch.testing.assert_close(rotated_intersection_pairs(a, b),
                               torch.tensor([1.0, 8 * (math.sqrt(2) - 1), 0.0], dtype=torch.float64))
    torch.testing.assert_close(rotated_iou_pairs(a, b)[:1], torch.tensor([1.0 / 7.0]))


def test_bench_velocity_cue_quick():
    """The probe bench: every stage scored on the held-out keyframes as they are and mirrored, over the same GT."""
    res = run_bench("velocity-cue", timeout=600.0)
    assert res["bench"] == "velocity-cue" and set(res["stages"]) == {"frames", "present", "temporal"}
    assert res["train_items"] == 4 * res["train_keyframes"] == 16 and res["val_keyframes"] == 2
    zero = {round(s[v]["l1_of_zero"], 6) for s in res["stages"].values() for v in ("identity", "mirror_y")}
    assert len(zero) == 1 and zero.pop() > 0  # a mirror keeps every speed: the same L1 of predicting 0
    counts = {v: {g: c["moving_gt"] for g, c in res["stages"]["frames"][v]["groups"].items()}
              for v in ("identity", "mirror_y")}
    assert counts["identity"] == counts["mirror_y"] and sum(counts["identity"].values()) > 0
    for s in res["stages"].values():
        for v in ("identity", "mirror_y"):
            for c in s[v]["groups"].values():
                assert -1.0 <= c["cosine_median"] <= 1.0 and 0.0 <= c["predicted_moving"] <= 1.0
                assert c["gt_speed_median"] > 1.0


def test_velocity_cue_mirrored_keyframe_has_mirrored_targets():
    """collect() on a keyframe mirrored y -> -y: the same GT boxes, vy negated, centre cells in mirrored rows."""
    from bench.velocity_cue import collect
    from beverse.data.augmentation import BevAug
    from beverse.data.dataset import BEVerseDataset
    from beverse.loading import load_model

    model = load_model("nano", ROOT / "sample_data" / "checkpoints" / "nano.pth", "cpu", "fp32").model
    sets = [collect(model, BEVerseDataset(ROOT / "sample_data", "v1.0-mini", model.cfg, eval_bev_aug=aug), 1,
                    ["present"]) for aug in (BevAug(), BevAug(flip_horizontal=True))]
    (v0, c0), (v1, c1) = [(s.velocity[0], s.cells[0]) for s in sets]
    h, w = model.cfg.head.det.grid.shape
    assert len(v0) == len(v1) > 0 and torch.equal(sets[0].group[0], sets[1].group[0])
    assert torch.allclose(v1, v0 * torch.tensor([1.0, -1.0]), atol=1e-4)
    moved = torch.stack([c0 // w, c0 % w], 1), torch.stack([c1 // w, c1 % w], 1)
    assert torch.equal(moved[0][:, 1], moved[1][:, 1])  # same column (x)
    assert torch.all((moved[0][:, 0] + moved[1][:, 0] - (h - 1)).abs() <= 1)  # mirrored row (y), up to the cell edge
    assert sets[0].inputs["present"][0].shape == (model.cfg.view_transformer.context_channels, h, w)


def test_velocity_cue_score_of_hand_made_vectors():
    from bench.velocity_cue import score

    target = torch.tensor([[3.0, 0.0], [0.0, 2.0], [0.0, -4.0], [0.1, 0.0], [0.0, 0.0]])
    pred = torch.tensor([[1.0, 0.0], [0.0, -0.2], [0.0, -1.0], [0.3, 0.4], [0.0, 0.0]])
    group = torch.tensor([0, 0, 1, 0, 1])
    s = score(pred, target, group, ["car", "bus"])
    car, bus = s["groups"]["car"], s["groups"]["bus"]
    assert car["moving_gt"] == 2 and bus["moving_gt"] == 1
    assert car["predicted_moving"] == 0.5 and bus["predicted_moving"] == 1.0  # 1.0 and 0.2 m/s; 1.0 m/s
    # cosines +1 and -1: torch's median of an even count is the lower one
    assert car["cosine_median"] == pytest.approx(-1.0) and bus["cosine_median"] == pytest.approx(1.0)
    assert car["speed_median"] == pytest.approx(0.2) and car["gt_speed_median"] == pytest.approx(2.0)
    assert s["static_speed_mean"] == pytest.approx((0.5 + 0.0) / 2)
    assert s["l1"] == pytest.approx((2.0 + 2.2 + 3.0 + 0.6 + 0.0) / 5)
    assert s["l1_of_zero"] == pytest.approx((3.0 + 2.0 + 4.0 + 0.1 + 0.0) / 5)
