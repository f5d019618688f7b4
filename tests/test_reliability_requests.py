"""Bad requests against the real studio API on loopback (fake dataset, primed nano model): every one gets a clear
4xx JSON error, none changes the server's state, and the server keeps serving afterwards.

Covered: unknown tokens, wrong types, huge / negative numbers, NaN / Infinity (query strings and JSON literals),
empty, malformed, deeply nested and oversized bodies (Content-Length and chunked), out-of-range pixels and grid
ranges that are inverted, empty, outside the trained BEV or would need gigabytes, raw malformed HTTP.
"""
from __future__ import annotations

import json
import socket

import pytest

from app.api import MAX_BODY_BYTES
from reliability_helpers import assert_serving, fake_studio_server

S = "sample-0-2"
GOOD_Y = {"min": -10.0, "max": 10.0, "step": 0.4}


def grid(x_min, x_max, step, y=GOOD_Y) -> dict:
    return {"x": {"min": x_min, "max": x_max, "step": step}, "y": y}


def raw_json(text: str) -> dict:
    """A body sent as-is (JSON with NaN / Infinity literals, which Python's json accepts)."""
    return {"content": text.encode(), "headers": {"content-type": "application/json"}}


# (method, url, httpx kwargs, expected status, text expected in the detail)
CASES = [
    # unknown tokens / names
    ("get", "/api/scenes/nope/samples", {}, 404, "unknown scene"),
    ("post", "/api/samples/nope/predict", {"json": {}}, 404, "unknown sample"),
    ("get", "/api/samples/nope/depth", {"params": {"u": 1, "v": 1}}, 404, "unknown sample"),
    ("get", "/api/samples/nope/bev/map_pred.png", {}, 404, "unknown sample"),
    ("get", f"/api/samples/{S}/bev/nope.png", {}, 404, "unknown layer"),
    ("get", "/api/recordings/nope.rrd", {}, 404, "no recording"),
    ("post", "/api/recordings", {"json": {"scene": "nope"}}, 404, "unknown scene"),
    ("put", "/api/grids", {"json": {"grids": {"lidar": grid(-20, 20, 0.4)}}}, 422, "unknown task"),
    ("post", f"/api/samples/{S}/predict", {"json": {"grids": {"lidar": grid(-20, 20, 0.4)}}}, 422, "unknown task"),
    ("get", f"/api/samples/{S}/depth", {"params": {"camera": "CAM_TOP", "u": 1, "v": 1}}, 422, "unknown camera"),
    ("get", "/api/samples/%00%ff%fe/depth", {"params": {"u": 1, "v": 1}}, 404, "unknown sample"),
    ("get", "/api/samples/" + "x" * 4000 + "/depth", {"params": {"u": 1, "v": 1}}, 404, "unknown sample"),
    # wrong types
    ("get", f"/api/samples/{S}/depth", {"params": {"u": "abc", "v": 1}}, 422, "valid number"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": "", "v": 1}}, 422, "valid number"),
    ("get", f"/api/samples/{S}/bev/map_pred.png", {"params": {"t": "1.5"}}, 422, "valid integer"),
    ("get", f"/api/samples/{S}/bev/map_pred.png", {"params": {"align": "perhaps"}}, 422, "valid boolean"),
    ("post", f"/api/samples/{S}/predict", {"json": {"score_threshold": "high"}}, 422, "valid number"),
    ("post", f"/api/samples/{S}/predict", {"json": {"align": [1]}}, 422, "valid boolean"),
    ("post", f"/api/samples/{S}/predict", {"json": {"grids": [1, 2]}}, 422, "valid dictionary"),
    ("post", f"/api/samples/{S}/predict", {"json": {"grids": {"map": "small"}}}, 422, "valid dictionary"),
    ("post", f"/api/samples/{S}/predict", {"json": {"unknown_field": 1}}, 422, "Extra inputs"),
    ("post", f"/api/samples/{S}/predict", {"json": [1, 2, 3]}, 422, "valid dictionary"),
    ("post", f"/api/samples/{S}/predict", {"json": "text"}, 422, "valid dictionary"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid("-20", 20, 0.4)}}}, 422, "valid number"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, True)}}}, 422, "valid number"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, None)}}}, 422, "valid number"),
    ("put", "/api/grids", {"json": {"grids": {"map": {"x": GOOD_Y}}}}, 422, "Field required"),
    ("put", "/api/grids", {"json": {"reset": "maybe"}}, 422, "valid boolean"),
    ("put", "/api/grids", {"json": {"reset": 0}}, 422, "valid boolean"),
    ("post", f"/api/samples/{S}/predict", {"json": {"temporal": "false"}}, 422, "valid boolean"),
    ("post", f"/api/samples/{S}/predict", {"json": {"score_threshold": "0.5"}}, 422, "valid number"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": 1.0}}, 422, "valid integer"),
    ("post", "/api/recordings", {"json": {"scene": 5}}, 422, "valid string"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": "zero"}}, 422, "valid integer"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": 0.5}}, 422, "integer"),
    # huge / negative numbers
    ("get", f"/api/samples/{S}/depth", {"params": {"u": "1e308", "v": 1}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": 1, "v": "-1e308"}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": "9" * 5000, "v": 1}}, 422, "outside"),
    ("get", f"/api/samples/{S}/bev/map_pred.png", {"params": {"t": -1}}, 422, "greater than or equal"),
    ("get", f"/api/samples/{S}/bev/map_pred.png", {"params": {"t": 10 ** 30}}, 422, "out of range"),
    ("get", f"/api/samples/{S}/bev/map_pred.png", {"params": {"t": "9" * 5000}}, 422, "integer"),
    ("post", f"/api/samples/{S}/predict", {"json": {"score_threshold": -0.1}}, 422, "greater than or equal"),
    ("post", f"/api/samples/{S}/predict", {"json": {"score_threshold": 1e300}}, 422, "less than or equal"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": -1}}, 422, "greater than or equal"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "stop": 0}}, 422, "greater than or equal"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": 2 ** 80}}, 422, "not inside"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": 0, "stop": 2 ** 80}}, 422, "not inside"),
    ("post", "/api/recordings", {"json": {"scene": "scene-0000", "start": 3, "stop": 2}}, 422, "not inside"),
    # NaN / Infinity
    ("get", f"/api/samples/{S}/depth", {"params": {"u": "nan", "v": 1}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": 1, "v": "inf"}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": "-Infinity", "v": "NaN"}}, 422, "outside"),
    ("post", f"/api/samples/{S}/predict", raw_json('{"score_threshold": NaN}'), 422, "finite number"),
    ("post", f"/api/samples/{S}/predict", raw_json('{"score_threshold": Infinity}'), 422, "finite number"),
    ("post", f"/api/samples/{S}/predict", raw_json('{"score_threshold": 1e999}'), 422, "finite number"),
    ("put", "/api/grids", raw_json('{"grids": {"map": {"x": {"min": NaN, "max": 20, "step": 0.4}, '
                                   '"y": {"min": -10, "max": 10, "step": 0.4}}}}'), 422, "finite number"),
    ("put", "/api/grids", raw_json('{"grids": {"map": {"x": {"min": -Infinity, "max": Infinity, "step": 1}, '
                                   '"y": {"min": -10, "max": 10, "step": 0.4}}}}'), 422, "finite number"),
    # empty / malformed / nested / oversized bodies
    ("put", "/api/grids", {"content": b"", "headers": {"content-type": "application/json"}}, 422, "Field required"),
    ("post", "/api/recordings", {"content": b""}, 422, "Field required"),
    ("put", "/api/grids", raw_json("{not json"), 422, "JSON decode error"),
    ("put", "/api/grids", raw_json('{"grids": {"map": '), 422, "JSON decode error"),
    ("post", f"/api/samples/{S}/predict", {"content": b"\x00\xff\xfe", "headers": {"content-type":
                                                                                   "application/json"}}, 400, "parsing the body"),
    ("post", f"/api/samples/{S}/predict", raw_json("[" * 50_000 + "]" * 50_000), 400, "parsing the body"),
    ("post", f"/api/samples/{S}/predict", raw_json('{"grids": ' + '{"a": ' * 2000 + "1" + "}" * 2001), 400,
     "parsing the body"),
    ("put", "/api/grids", {"content": b"x" * (MAX_BODY_BYTES + 1), "headers": {"content-type": "application/json"}},
     413, "over the limit"),
    ("post", f"/api/samples/{S}/predict", {"content": (b"{" * 1024 for _ in range(2048)),
                                           "headers": {"content-type": "application/json"}}, 413, "over the limit"),
    ("put", "/api/grids", {"json": {"grids": {f"t{i}": grid(-20, 20, 0.4) for i in range(3000)}}}, 422,
     "unknown task"),  # big (about 300 kB) but under the limit
    # out-of-range pixels
    ("get", f"/api/samples/{S}/depth", {"params": {"u": 352, "v": 10}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": 351.5, "v": 10}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": 10, "v": 128}}, 422, "outside"),
    ("get", f"/api/samples/{S}/depth", {"params": {"u": -0.001, "v": 10}}, 422, "outside"),
    # grid ranges
    ("put", "/api/grids", {"json": {"grids": {"map": grid(20, -20, 0.4)}}}, 422, "empty or inverted"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(5, 5, 0.4)}}}, 422, "empty or inverted"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, 0)}}}, 422, "must be positive"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, -0.4)}}}, 422, "must be positive"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-80, 20, 0.4)}}}, 422, "leaves the trained BEV"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-1e308, 1e308, 1e300)}}}, 422, "leaves the trained BEV"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, 0.001, {"min": -10, "max": 10, "step": 0.001})
                                              }}}, 422, "MiB"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, 1e-320)}}}, 422, "MiB"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, 1e-5)}}}, 422, "MiB"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-1, 1, 0.5)}}}, 422, "at least"),
    ("put", "/api/grids", {"json": {"grids": {"map": grid(-20, 20, 100)}}}, 422, "at least"),
    ("post", f"/api/samples/{S}/predict", {"json": {"grids": {"motion": grid(-50, 50, 0.01)}}}, 422, "MiB"),
    ("post", f"/api/samples/{S}/predict", {"json": {"grids": {"3dod": grid(0, 0, 0.4)}}}, 422, "empty or inverted"),
    # methods / routes
    ("delete", "/api/grids", {}, 405, "Method Not Allowed"),
    ("get", "/api/samples/x/predict", {}, 405, "Method Not Allowed"),
    ("get", "/api/nothing/here", {}, 404, "Not Found"),
]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    with fake_studio_server(tmp_path_factory, "requests") as pair:
        yield pair


@pytest.fixture(scope="module")
def client(served):
    return served[1]


@pytest.fixture(scope="module")
def grids_before(client):
    return client.get("/api/grids").json()


@pytest.mark.parametrize("method, url, kwargs, status, needle", CASES,
                         ids=[f"{i}-{c[0]}-{c[1][:40]}" for i, c in enumerate(CASES)])
def test_bad_request_is_a_clear_4xx(client, grids_before, method, url, kwargs, status, needle):
    r = client.request(method.upper(), url, **kwargs)
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert needle in json.dumps(body["detail"]), body
    assert len(r.content) < 20_000, "errors echo a bounded part of the input"
    assert client.get("/api/grids").json() == grids_before, "a refused request changes nothing"


def _raw(port: int, data: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(data)
        s.shutdown(socket.SHUT_WR)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


@pytest.mark.parametrize("data, status", [
    (b"GARBAGE\r\n\r\n", b"400"),
    (b"PUT /api/grids HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: abc\r\n\r\n{}", b"400"),
    (b"PUT /api/grids HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 99999999999\r\nContent-Type: application/json\r\n\r\n{",
     b"413"),
    (b"POST /api/recordings HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n", b"400"),
])
def test_malformed_http_is_refused(served, data, status):
    port = int(served[0].url.rsplit(":", 1)[1])
    reply = _raw(port, data)
    assert reply.startswith(b"HTTP/1.1 " + status), reply[:200]
    assert_serving(served[1])


def test_still_serving_and_predicting_after_all_bad_input(client, grids_before):
    assert_serving(client)
    r = client.post(f"/api/samples/{S}/predict", json={"score_threshold": 0.5})
    assert r.status_code == 200 and r.json()["sample_token"] == S
    assert client.get(f"/api/samples/{S}/depth", params={"u": 176, "v": 64}).status_code == 200
    assert client.get("/api/grids").json() == grids_before
    stats = client.get("/api/stats").json()
    assert stats["totals"]["predictions"] >= 1
