"""Every flag of every sub-command is checked by argparse (``beverse.cli_args``): a bad value ends in exactly one
``error: argument --flag: ...`` line and exit code 2, never a traceback (issue 14, item 7: ``beverse serve
--cache-mb 0``, ``--threads -1``, ``--port 70000`` and ``--recordings <a file>`` used to end in tracebacks)."""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from beverse import cli_args
from beverse.cli import main as beverse_main

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    a_file = root / "a-file"
    a_file.write_text("x")
    return {"file": str(a_file), "dir": str(root), "missing": str(root / "missing.pth"),
            "under_file": str(a_file / "sub")}


def _base(command: str, paths: dict) -> list[str]:
    return {"train": ["--config", "nano", "--dataroot", "x", "--out", paths["dir"] + "/t"],
            "eval": ["--config", "nano", "--dataroot", "x", "--out", paths["dir"] + "/e"],
            "export": ["--checkpoint", paths["file"], "--out", paths["dir"] + "/w.pth", "--config", "nano"],
            "generate": ["--out", paths["dir"] + "/g"],
            "record": ["--out", paths["dir"] + "/r.rrd"]}.get(command, [])


CASES = [
    ("serve", "--port", "70000"), ("serve", "--port", "-1"), ("serve", "--port", "abc"),
    ("serve", "--viser-port", "65536"), ("serve", "--rerun-port", "1e3"), ("serve", "--rerun-grpc-port", ""),
    ("serve", "--cache-mb", "0"), ("serve", "--cache-mb", "-5"), ("serve", "--threads", "-1"),
    ("serve", "--threads", "0"), ("serve", "--recordings", "{file}"), ("serve", "--recordings", "{under_file}"),
    ("serve", "--recordings-quota-mb", "0"), ("serve", "--max-queue", "0"),
    ("serve", "--rerun-memory-limit", "200%"), ("serve", "--rerun-memory-limit", "lots"),
    ("serve", "--config", "huge"), ("serve", "--host", "http://x/"), ("serve", "--allow-host", "a b"),
    ("serve", "--device", "quantum"), ("serve", "--precision", "fp8"),
    ("record", "--out", "{dir}/x.txt"), ("record", "--score-threshold", "2"), ("record", "--score-threshold", "nan"),
    ("record", "--threads", "0"), ("record", "--config", "huge"), ("record", "--out", "{under_file}.rrd"),
    ("train", "--epochs", "0"), ("train", "--lr", "-1"), ("train", "--lr", "nan"), ("train", "--workers", "-1"),
    ("train", "--batch-size", "0"), ("train", "--max-iters", "0"), ("train", "--depth-weight", "-1"),
    ("train", "--config", "huge"), ("train", "--out", "{file}"), ("train", "--resume", "{missing}"),
    ("train", "--log-every", "0"), ("train", "--threads", "0"),
    ("eval", "--limit", "0"), ("eval", "--batch-size", "0"), ("eval", "--workers", "-2"), ("eval", "--out", "{file}"),
    ("eval", "--config", "huge"), ("eval", "--threads", "-3"),
    ("export", "--checkpoint", "{missing}"), ("export", "--out", "{dir}"), ("export", "--config", "huge"),
    ("generate", "--scenes", "0"), ("generate", "--samples-per-scene", "-3"), ("generate", "--jpeg-quality", "101"),
    ("generate", "--image-size", "10x10"), ("generate", "--out", "{file}"), ("generate", "--seed", "-1"),
    ("generate", "--lidar-beams", "0"),
    ("info", "--config", "huge"),
    ("bench", "load --clients", "0"), ("bench", "load --duration", "-1"), ("bench", "load --cache-mb", "0"),
    ("bench", "load --samples", "0"), ("bench", "load --max-queue", "0"), ("bench", "e2e --reps", "0"),
    ("bench", "pool --threads", "0"), ("bench", "load --save", "{dir}"), ("bench", "e2e --config", "nano,huge"),
    ("bench", "e2e --warmup", "-1"), ("bench", "future --shapes", "weird"), ("bench", "future --size", "0"),
    ("bench", "pool --frames", "0"), ("bench", "pool --shapes", ","), ("bench", "viewer --config", "huge"),
    ("bench", "studio --config", "huge"),
]


@pytest.mark.parametrize("command,flag,value", CASES)
def test_a_bad_value_is_one_error_line(command, flag, value, paths, capsys):
    *sub, flag_name = flag.split()
    argv = [command, *sub, *_base(command, paths), flag_name, value.format(**paths)]
    assert beverse_main(argv) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    assert f"argument {flag_name}" in errors[0], errors[0]
    assert "Traceback" not in err


@pytest.mark.parametrize("args", [["--cache-mb", "0"], ["--threads", "-1"], ["--port", "70000"],
                                  ["--recordings", "{file}"]])
def test_the_reported_serve_flags_in_a_real_process(args, paths):
    """The four cases of the issue, as a user runs them."""
    r = subprocess.run([sys.executable, "-m", "beverse", "serve", *[a.format(**paths) for a in args]], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and args[0] in errors[0] and "Traceback" not in r.stderr, r.stderr


def test_the_defaults_and_good_values_parse(paths):
    from app.cli import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args([])
    assert (a.port, a.viser_port, a.rerun_port, a.rerun_grpc_port) == (None, None, None, None)  # = default, free
    assert a.rerun_memory_limit == "25%" and a.recordings_quota_mb == 1024 and a.max_queue >= 1
    a = p.parse_args(["--port", "0", "--viser-port", "65535", "--cache-mb", "1", "--threads", "1", "--recordings",
                      paths["dir"] + "/new/deeper", "--rerun-memory-limit", "2GB", "--host", "::1",
                      "--allow-host", "studio.lan"])
    assert a.port == 0 and a.viser_port == 65535 and a.cache_mb == 1 and a.rerun_memory_limit == "2GB"
    assert not Path(paths["dir"], "new").exists(), "parsing creates nothing"


@pytest.mark.parametrize("fn,good,bad", [
    (cli_args.port, {"0": 0, "8080": 8080, " 65535 ": 65535}, ["65536", "-1", "8080.0", "", "0x50"]),
    (cli_args.positive_int, {"1": 1, "42": 42}, ["0", "-3", "1.5", "one"]),
    (cli_args.non_negative_int, {"0": 0}, ["-1"]),
    (cli_args.megabytes, {"1": 1, "1024": 1024}, ["0", "-1", str(2 ** 41)]),
    (cli_args.positive_float, {"0.5": 0.5, "1e-3": 1e-3}, ["0", "-1", "nan", "inf", "x"]),
    (cli_args.percent_or_bytes, {"25%": "25%", "100%": "100%", "2GB": "2GB", "512MiB": "512MiB", "1000": "1000"},
     ["0%", "101%", "-5%", "lots", "2 GB extra", ""]),
    (cli_args.float_in(0.0, 1.0), {"0": 0.0, "1": 1.0, "0.3": 0.3}, ["1.01", "-0.1", "nan"]),
])
def test_value_types(fn, good, bad):
    for text, value in good.items():
        assert fn(text) == value
    for text in bad:
        with pytest.raises(argparse.ArgumentTypeError):
            fn(text)
