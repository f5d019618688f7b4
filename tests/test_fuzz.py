"""Schemathesis fuzzing of the live studio API (OpenAPI schema served by the real uvicorn server on loopback, fake
dataset, primed nano model): every operation, positive and negative generation, once with free path parameters and
once with real tokens / layers / recording names / scenes (so the model, the grids and the recorder are reached).
Checks: no server error (5xx), documented status codes, the response body and the content type conform to the
schema, negative data is rejected. ``BEVERSE_FUZZ_EXAMPLES`` sets the examples per operation and mode (15 here);
the ``slow`` test runs ``BEVERSE_FUZZ_LONG_EXAMPLES`` (60) with random seeds."""
from __future__ import annotations

import collections
import os
import time
from dataclasses import dataclass, field

import hypothesis.strategies as st
import pytest
import requests
import schemathesis
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance, negative_data_rejection,
                                                response_schema_conformance, status_code_conformance)

from reliability_helpers import assert_serving, studio_server
from test_app_fixtures import FakeDataset, primed_model
from viewers.frame import BevLayer

EXAMPLES = int(os.environ.get("BEVERSE_FUZZ_EXAMPLES", "15"))
LONG_EXAMPLES = int(os.environ.get("BEVERSE_FUZZ_LONG_EXAMPLES", "60"))
CHECKS = [not_a_server_error, status_code_conformance, response_schema_conformance, content_type_conformance]


@dataclass
class FuzzReport:
    calls: collections.Counter = field(default_factory=collections.Counter)  # (operation, mode, status) -> n
    failures: list[tuple[str, str, int, str]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: collections.Counter = field(default_factory=collections.Counter)  # operation -> wall time

    @property
    def total(self) -> int:
        return sum(self.calls.values())

    def statuses(self) -> collections.Counter:
        out: collections.Counter = collections.Counter()
        for (_, _, status), n in self.calls.items():
            out[status] += n
        return out


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("fuzz")
    dataset = FakeDataset(n_scenes=2, n_samples=2, root=root / "data")  # recordings of at most 2 keyframes
    with studio_server(primed_model(), dataset, root) as (srv, client):
        made = client.post("/api/recordings", json={"scene": "scene-0000", "start": 0, "stop": 1})
        assert made.status_code == 201
        yield srv, client, made.json()["name"]


def _real_values(op_path: str, recording: str) -> dict[str, st.SearchStrategy]:
    samples = ["sample-0-0", "nope"]  # one real keyframe (its first frame: one image set), so the model work
    # per case is the switches / grids the fuzzer picks, cached after the first time
    scenes = ["scene-0000", "scene-tok-1"]
    values = {"name": st.sampled_from([recording, "nope.rrd"]),
              "layer": st.sampled_from([layer.value for layer in BevLayer] + ["nope"]),
              "token": st.sampled_from(scenes if op_path.startswith("/api/scenes") else samples)}
    return {k: v for k, v in values.items() if "{" + k + "}" in op_path}


def _with_real_values(strategy: st.SearchStrategy, op_path: str, recording: str) -> st.SearchStrategy:
    fixed = _real_values(op_path, recording)
    scene = st.sampled_from(["scene-0000", "nope"]) if op_path == "/api/recordings" else st.none()

    def apply(args):
        case, values, scene_name = args
        if case.path_parameters is not None:
            case.path_parameters.update({k: v for k, v in values.items() if k in case.path_parameters})
        # only a string scene is swapped: a negative case whose mutation made ``scene`` a non-string must stay
        # invalid (any string is a valid scene, so such a mutation is the only one on this field)
        if scene_name is not None and isinstance(case.body, dict) and isinstance(case.body.get("scene"), str):
            case.body["scene"] = scene_name
        return case

    return st.tuples(strategy, st.fixed_dictionaries(fixed), scene).map(apply)


def _runner(url, session, report: FuzzReport, label: str, mode: str, checks):
    def run(case):
        t0 = time.perf_counter()
        response = case.call(base_url=url, session=session, timeout=300)
        report.seconds[label] += time.perf_counter() - t0
        report.calls[(label, mode, response.status_code)] += 1
        try:
            case.validate_response(response, checks=checks)
        except BaseException as exc:  # schemathesis raises a FailureGroup (a BaseExceptionGroup)
            report.failures.append((label, mode, response.status_code, str(exc)[:2000]))
    return run


def fuzz(url: str, recording: str, examples: int, derandomize: bool = True) -> FuzzReport:
    """Run every operation x (positive, negative) x (free, real path values) for ``examples`` cases each."""
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
    report = FuzzReport()
    session = requests.Session()
    for result in schema.get_all_operations():
        op = result.ok()
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            for real in (False, True):
                strategy = op.as_strategy(generation_mode=mode)
                if real:
                    if not _real_values(op.path, recording) and op.path != "/api/recordings":
                        continue
                    strategy = _with_real_values(strategy, op.path, recording)
                checks = CHECKS + ([negative_data_rejection] if mode is GenerationMode.NEGATIVE else [])
                run = _runner(url, session, report, op.label, mode.value, checks)
                try:
                    given(strategy)(settings(max_examples=examples, deadline=None, database=None,
                                             derandomize=derandomize, suppress_health_check=list(HealthCheck),
                                             phases=[Phase.generate])(run))()
                except Unsatisfiable:  # no negative data exists for an operation without parameters
                    report.skipped.append(f"{op.label} {mode.value}")
    return report


def _check(report: FuzzReport, served) -> None:
    print(f"\nfuzz: {report.total} cases, statuses {dict(sorted(report.statuses().items()))}, "
          f"{len(report.failures)} failures, skipped (no negative data): {len(report.skipped)}; seconds per "
          f"operation {dict((k, round(v, 1)) for k, v in report.seconds.most_common())}")
    assert not report.failures, "\n\n".join(f"{op} [{mode}] {status}\n{text}" for op, mode, status, text in
                                            report.failures[:5])
    assert not any(status >= 500 for status in report.statuses())
    operations = {op for op, _, _ in report.calls}
    assert len(operations) == 13, operations  # DELETE /api/recordings/{name} is the 13th
    assert report.statuses()[200] > 0 and report.statuses()[422] > 0 and report.statuses()[404] > 0
    _, client, _ = served
    assert_serving(client)
    assert client.put("/api/grids", json={"reset": True}).status_code == 200
    assert client.post("/api/samples/sample-0-1/predict", json={}).status_code == 200


def test_fuzz_the_openapi_schema(served):
    srv, _, recording = served
    report = fuzz(srv.url, recording, EXAMPLES)
    assert report.total >= 13 * EXAMPLES
    _check(report, served)


@pytest.mark.slow
def test_fuzz_the_openapi_schema_long(served):
    srv, _, recording = served
    report = fuzz(srv.url, recording, LONG_EXAMPLES, derandomize=False)
    _check(report, served)
