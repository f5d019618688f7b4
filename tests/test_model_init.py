"""The seeded fresh initialisation (`beverse.model.init`) and the untrained floor it gives `beverse eval`."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fakes import toy_config  # noqa: E402

from beverse.cli import main as cli_main  # noqa: E402
from beverse.loading import load_model  # noqa: E402
from beverse.model.heads.detection import HEATMAP_INIT_BIAS  # noqa: E402
from beverse.model.init import fresh_model  # noqa: E402

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"


def _equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_fresh_model_is_seeded_has_the_priors_and_leaves_the_rng_alone():
    cfg = toy_config()
    torch.manual_seed(123)
    expected_next = torch.rand(3)
    torch.manual_seed(123)
    a = fresh_model(cfg, 0)
    assert torch.equal(torch.rand(3), expected_next)  # the caller's RNG stream is untouched
    assert _equal(a, fresh_model(cfg, 0)) and not _equal(a, fresh_model(cfg, 1))
    for head in a.pts_bbox_head.task_decoders["3dod"].task_heads:
        assert torch.all(head.heatmap[-1].bias == HEATMAP_INIT_BIAS)


def test_load_model_random_init_is_the_fresh_model_and_excludes_a_checkpoint(tmp_path):
    cfg = toy_config()
    loaded = load_model(cfg, None, device="cpu", fuse=False, init_seed=5)
    assert loaded.random_weights and loaded.checkpoint is None and not loaded.model.training
    assert _equal(loaded.model, fresh_model(cfg, 5))
    with pytest.raises(ValueError, match="exclude each other"):
        load_model(cfg, tmp_path / "w.pth", device="cpu", fuse=False, init_seed=5)


@pytest.mark.skipif(not SAMPLE_DATA.is_dir(), reason="no sample_data")
def test_eval_cli_scores_the_untrained_floor(tmp_path, capsys):
    out = tmp_path / "floor"
    assert cli_main(["eval", "--config", "nano", "--dataroot", str(SAMPLE_DATA), "--random-init", "0",
                     "--limit", "1", "--threads", "1", "--out", str(out)]) == 0
    assert "loaded untrained nano (fresh init, seed 0) on cpu" in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert all(v is not None and math.isfinite(v) and 0.0 <= v <= 100.0 for v in metrics["map"].values())
    assert cli_main(["eval", "--config", "nano", "--dataroot", str(SAMPLE_DATA), "--random-init", "0",
                     "--checkpoint", "x.pth", "--out", str(tmp_path / "x")]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
