"""Bad checkpoints: ``beverse serve --checkpoint BAD`` exits with code 2 and one clear message (the file and the
reason), never a traceback; a pickle that tries to run code is refused by ``weights_only=True`` and its code does
not run; non-finite weights are reported by name. Run in-process through the CLI entry (the model is built and
the checkpoint loaded before any server starts), plus one real subprocess."""
from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
import torch.nn as nn

from app.cli import add_arguments as serve_arguments
from app.cli import main as serve_main
from beverse.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from beverse.config import get_config
from beverse.model.beverse import BEVerse

REPO = Path(__file__).resolve().parents[1]


class _RunsCode:
    """Unpickling this calls ``exec`` with code that writes a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    model = BEVerse(get_config("nano"))
    path = tmp_path_factory.mktemp("ckpt") / "good.pth"
    save_checkpoint(model, path, meta={"note": "random weights"})
    return path, {k: v.clone() for k, v in model.state_dict().items()}


def _serve(path: Path, capsys) -> tuple[int, str]:
    p = argparse.ArgumentParser()
    serve_arguments(p)
    rc = serve_main(p.parse_args(["--checkpoint", str(path), "--no-viser", "--no-rerun", "--port", "0",
                                  "--dataroot", "/nonexistent-dataroot"]))
    return rc, capsys.readouterr().err


def _first_float_key(sd: dict[str, torch.Tensor]) -> str:
    return next(k for k, v in sd.items() if v.is_floating_point() and v.numel() > 1)


def _make(kind: str, good: tuple[Path, dict], tmp: Path) -> tuple[Path, list[str]]:
    """Write a bad checkpoint of ``kind``; returns its path and texts the error message must contain."""
    path = tmp / f"{kind}.pth"
    good_path, sd = good
    data = good_path.read_bytes()
    key = _first_float_key(sd)
    if kind.startswith("truncated"):
        cut = {"truncated-head": 10, "truncated-half": len(data) // 2, "truncated-tail": len(data) - 100}[kind]
        path.write_bytes(data[:cut])
        return path, ["corrupt or truncated"]
    if kind == "empty":
        path.write_bytes(b"")
        return path, ["corrupt or truncated"]
    if kind == "garbage":
        path.write_bytes(os.urandom(4096))
        return path, ["refused by the safe loader", "not a plain tensor checkpoint or it is corrupt"]
    if kind == "zip-not-torch":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("hello.txt", "not a checkpoint")
        return path, ["corrupt or truncated"]
    if kind == "directory":
        path.mkdir()
        return path, ["not found"]
    if kind == "missing":
        return tmp / "does-not-exist.pth", ["not found"]
    if kind == "wrong-architecture":
        torch.save(nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8)).state_dict(), path)
        return path, ["does not match", "missing in checkpoint", "unexpected in checkpoint"]
    if kind == "renamed-keys":
        torch.save({"state_dict": {"encoder." + k: v for k, v in sd.items()}}, path)
        return path, ["does not match", "missing in checkpoint"]
    if kind == "mis-shaped":
        bad = dict(sd)
        bad[key] = torch.zeros(*sd[key].shape[:-1], sd[key].shape[-1] + 1)
        torch.save({"state_dict": bad}, path)
        return path, ["different shape", key]
    if kind == "missing-key":
        bad = dict(sd)
        del bad[key]
        torch.save({"state_dict": bad}, path)
        return path, ["missing in checkpoint", key]
    if kind == "nan-weights":
        bad = dict(sd)
        bad[key] = torch.full_like(sd[key], float("nan"))
        torch.save({"state_dict": bad}, path)
        return path, ["non-finite", key]
    if kind == "inf-weights":
        bad = dict(sd)
        bad[key] = sd[key].clone()
        bad[key].view(-1)[0] = float("inf")
        torch.save({"state_dict": bad}, path)
        return path, ["non-finite", key]
    if kind == "not-a-dict":
        torch.save([torch.zeros(3)], path)
        return path, ["holds a list"]
    if kind == "no-state-dict":
        torch.save({}, path)
        return path, ["no state_dict"]
    if kind == "non-tensor-entry":
        torch.save({"state_dict": {**sd, key: "a string"}}, path)
        return path, ["not a tensor", key]
    if kind == "complex-dtype":
        bad = dict(sd)
        bad[key] = torch.zeros(sd[key].shape, dtype=torch.complex64)
        torch.save({"state_dict": bad}, path)
        return path, ["dtype", key]
    raise AssertionError(kind)


KINDS = ["truncated-head", "truncated-half", "truncated-tail", "empty", "garbage", "zip-not-torch", "directory",
         "missing", "wrong-architecture", "renamed-keys", "mis-shaped", "missing-key", "nan-weights", "inf-weights",
         "not-a-dict", "no-state-dict", "non-tensor-entry", "complex-dtype"]


@pytest.mark.parametrize("kind", KINDS)
def test_serve_refuses_a_bad_checkpoint(kind, good, tmp_path, capsys):
    path, needles = _make(kind, good, tmp_path)
    rc, err = _serve(path, capsys)
    assert rc == 2, err
    assert err.startswith("error: ") and "Traceback" not in err
    assert str(path) in err or path.name in err
    for needle in needles:
        assert needle in err, (needle, err)


@pytest.mark.parametrize("container", ["torch-zip", "plain-pickle"])
def test_a_pickle_that_runs_code_is_refused_and_does_not_run(container, tmp_path, capsys):
    marker = tmp_path / "marker.txt"
    path = tmp_path / "evil.pth"
    payload = {"state_dict": {"x": torch.zeros(2)}, "hook": _RunsCode(marker)}
    if container == "torch-zip":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload))
    rc, err = _serve(path, capsys)
    assert rc == 2 and "Traceback" not in err
    assert "weights_only=True" in err and "refused" in err
    assert "False" not in err, "never advise weights_only=False"
    if container == "torch-zip":
        assert "exec" in err and "could run code" in err
    assert not marker.exists(), "the pickled code must not run"


def test_a_good_checkpoint_loads_and_a_prefixed_one_too(good, tmp_path):
    path, sd = good
    model = BEVerse(get_config("nano"))
    assert load_checkpoint(model, path).ok
    prefixed = tmp_path / "ddp.pth"
    torch.save({"meta": {}, "state_dict": {"module." + k: v for k, v in sd.items()}}, prefixed)
    rep = load_checkpoint(BEVerse(get_config("nano")), prefixed)
    assert rep.ok and rep.loaded == len(sd)


def test_a_refused_checkpoint_leaves_the_model_untouched(good, tmp_path):
    _, sd = good
    torch.manual_seed(1)
    model = BEVerse(get_config("nano"))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    path, _ = _make("nan-weights", good, tmp_path)
    with pytest.raises(CheckpointError):
        load_checkpoint(model, path)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_serve_subprocess_with_a_truncated_checkpoint(good, tmp_path):
    path, _ = _make("truncated-half", good, tmp_path)
    proc = subprocess.run([sys.executable, "-m", "beverse", "serve", "--checkpoint", str(path), "--no-viser",
                           "--no-rerun", "--port", "0"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "corrupt or truncated" in proc.stderr and str(path) in proc.stderr
