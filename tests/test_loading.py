"""beverse.loading: device and precision resolution, load_model's checkpoint round trip and its errors."""
from __future__ import annotations

import argparse

import pytest
import torch

from beverse.checkpoint import CheckpointError, save_checkpoint
from beverse.config import get_config
from beverse.loading import (DeviceError, LoadedModel, Precision, add_runtime_arguments, cpu_flags, cpu_has_bf16,
                             load_model, resolve_device, resolve_precision)
from beverse.model.beverse import BEVerse
from beverse.testing import random_batch


def test_resolve_device_auto_and_cpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")


def test_cuda_requested_without_cuda_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(DeviceError, match="CUDA is not available.*--device cpu"):
        resolve_device("cuda")
    with pytest.raises(DeviceError, match="CUDA is not available"):
        resolve_device("cuda:1")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    with pytest.raises(DeviceError):  # load_model checks the device before it builds anything
        load_model("nano", None, device="cuda", fuse=False)


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n\n"
                    "processor\t: 1\nflags\t\t: fpu\n")
    assert cpu_flags(info) == {"fpu", "sse", "avx512f", "amx_bf16", "amx_tile"}
    assert cpu_flags(tmp_path / "missing") == frozenset()


@pytest.mark.parametrize("flags,expected", [
    ({"avx2", "avx512f", "amx_bf16"}, Precision.BF16),  # Sapphire Rapids
    ({"avx512f", "avx512_bf16"}, Precision.BF16),  # Cooper Lake / Zen 4
    ({"avx2", "avx512f", "avx512bw"}, Precision.FP32),  # AVX-512 without bf16 arithmetic
    (set(), Precision.FP32),
])
def test_auto_precision_on_the_cpu_follows_the_bf16_flags(flags, expected):
    assert cpu_has_bf16(flags) is (expected is Precision.BF16)
    assert resolve_precision("auto", "cpu", flags=flags) is expected


def test_explicit_precisions_and_errors(monkeypatch):
    assert resolve_precision("fp32", "cpu") is Precision.FP32
    assert resolve_precision("BF16", "cpu") is Precision.BF16
    assert resolve_precision(Precision.FP32, "cpu") is Precision.FP32
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        resolve_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="unknown precision 'int8'"):
        resolve_precision("int8", "cpu")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision("auto", torch.device("cuda")) is Precision.FP16
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision("auto", torch.device("cuda")) is Precision.BF16
    assert resolve_precision("fp16", torch.device("cuda")) is Precision.FP16


def test_precision_autocast_context():
    with Precision.FP32.autocast("cpu"):
        assert not torch.is_autocast_enabled("cpu")
    with Precision.BF16.autocast("cpu"):
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
        y = torch.ones(2, 3) @ torch.ones(3, 2)
    assert y.dtype == torch.bfloat16 and Precision.BF16.dtype == torch.bfloat16


def test_runtime_arguments():
    parser = argparse.ArgumentParser()
    add_runtime_arguments(parser)
    args = parser.parse_args([])
    assert (args.device, args.precision) == ("auto", "auto")
    args = parser.parse_args(["--device", "CUDA:0", "--precision", "bf16"])
    assert (args.device, args.precision) == ("cuda:0", "bf16")
    with pytest.raises(SystemExit):
        parser.parse_args(["--device", "gpu"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--precision", "fp8"])


def test_load_model_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    src = BEVerse(get_config("nano")).eval()
    path = tmp_path / "nano.pth"
    save_checkpoint(src, path, meta={"config": "nano"})
    loaded = load_model("nano", path, device="cpu", precision="fp32", fuse=False)
    assert isinstance(loaded, LoadedModel)
    assert (loaded.random_weights, loaded.checkpoint, loaded.device, loaded.precision) == (
        False, str(path), torch.device("cpu"), Precision.FP32)
    model = loaded.model
    assert not model.training
    sd, ref = model.state_dict(), src.state_dict()
    assert sd.keys() == ref.keys() and all(torch.equal(sd[k], ref[k]) for k in ref)
    b = random_batch(src.cfg)
    with torch.inference_mode():
        assert torch.equal(model(b).outputs["map"], src(b).outputs["map"])
    fresh = load_model(get_config("nano"), None, device="cpu", fuse=False)
    assert fresh.random_weights and fresh.checkpoint is None


def test_load_model_bad_checkpoint_and_preset(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a plain tensor checkpoint or it is corrupt"):
        load_model("nano", bad, device="cpu")
    with pytest.raises(CheckpointError, match="not found"):
        load_model("nano", tmp_path / "missing.pth", device="cpu")
    wrong = tmp_path / "tiny_weights.pth"
    torch.save({"state_dict": {"transformer.depthnet.weight": torch.zeros(5, 5, 1, 1)}}, wrong)
    with pytest.raises(CheckpointError, match="does not match the model"):
        load_model("nano", wrong, device="cpu")
    with pytest.raises(KeyError):
        load_model("no-such-preset", None, device="cpu")


def test_load_model_fuses_for_the_precision(tmp_path):
    from beverse.inference.fuse import FusedBEVerse

    torch.manual_seed(0)
    src = BEVerse(get_config("nano")).eval()
    path = tmp_path / "nano.pth"
    save_checkpoint(src, path)
    loaded = load_model("nano", path, device="cpu", precision="bf16")  # fuse=True is the default
    assert isinstance(loaded.model, FusedBEVerse) and not loaded.model.training
    assert loaded.precision is Precision.BF16 and loaded.model.precision is Precision.BF16
    assert loaded.model.trainable_parameters() == src.trainable_parameters()
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        load_model("nano", path, device="cpu", precision="fp16")
