"""Attacks from other web pages against a real ``beverse serve`` process on 127.0.0.1 (sample_data, viser on,
rerun off): DNS rebinding (a foreign ``Host``), cross-origin writes, form posts and websocket upgrades (a foreign
``Origin``), no-cors sub-resource requests (``Sec-Fetch-Site: cross-site``), against the API and the viser server;
and the access token of ``--require-token`` (the same one ``--allow-remote`` turns on) for both. Every one of these
requests was served before the guard (issue 14, item 1)."""
from __future__ import annotations

import json
import re
import socket

import httpx
import pytest
import viser
import websockets.exceptions
from websockets.sync.client import connect

from test_server_lifecycle import Serve, free_ports

EVIL = "http://evil.example"
SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    api, vis = free_ports(2)
    with Serve("--port", str(api), "--viser-port", str(vis), "--no-rerun", "--recordings",
                str(tmp_path_factory.mktemp("sec") / "rec")).running() as srv:
        srv.viser_port = vis
        yield srv


@pytest.fixture(scope="module")
def sample(studio):
    scene = httpx.get(studio.url + "/api/scenes", timeout=10).json()[0]["token"]
    return httpx.get(f"{studio.url}/api/scenes/{scene}/samples", timeout=10).json()[0]["token"]


def _raw(port: int, head: str) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(head.encode())
        out = b""
        while chunk := s.recv(65536):
            out += chunk
            if b"\r\n\r\n" in out and len(out) > 4096:
                break
    return out


def _refused(r: httpx.Response, status: int = 403, needle: str = "") -> None:
    assert r.status_code == status, (r.status_code, r.text[:300])
    assert r.headers["content-type"].startswith("application/json")
    detail = r.json()["detail"]
    assert needle in detail, detail


# -- API --------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "127.0.0.1.evil.example",
                                  "localhost.evil.example", "0.0.0.0", "[::ffff:7f00:1].evil", "x" * 5000])
@pytest.mark.parametrize("method,path", [("GET", "/api/health"), ("GET", "/"), ("GET", "/docs"),
                                         ("GET", "/openapi.json"), ("PUT", "/api/grids")])
def test_a_foreign_host_is_refused(studio, host, method, path):
    r = httpx.request(method, studio.url + path, headers={"Host": host}, json={"reset": True} if method == "PUT"
                      else None, timeout=30)
    _refused(r, 403, "is not allowed")
    assert len(r.content) < 1000  # the 5000-character Host is not echoed whole


def test_a_missing_host_is_refused(studio):
    port = int(studio.url.rsplit(":", 1)[1])
    reply = _raw(port, "GET /api/health HTTP/1.0\r\n\r\n")
    assert reply.startswith(b"HTTP/1.1 403") or reply.startswith(b"HTTP/1.0 403"), reply[:200]


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "LOCALHOST", "[::1]"])
def test_loopback_names_are_served(studio, host):
    port = studio.url.rsplit(":", 1)[1]
    r = httpx.get(studio.url + "/api/health", headers={"Host": f"{host}:{port}"}, timeout=30)
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_a_foreign_origin_cannot_change_the_grids(studio):
    before = httpx.get(studio.url + "/api/grids", timeout=30).json()
    grid = {"map": {"x": {"min": -15.0, "max": 15.0, "step": 0.6}, "y": {"min": -30.0, "max": 30.0, "step": 0.6}}}
    for origin in (EVIL, "null", "http://127.0.0.1.evil.example:8000", "file://", "chrome-extension://abc"):
        r = httpx.put(studio.url + "/api/grids", json={"grids": grid}, headers={"Origin": origin}, timeout=30)
        _refused(r, 403, "foreign origin")
    assert httpx.get(studio.url + "/api/grids", timeout=30).json() == before
    # the studio's own pages (landing page, viser on its own port) are same-site and may
    own = httpx.put(studio.url + "/api/grids", json={"reset": True},
                    headers={"Origin": f"http://127.0.0.1:{studio.viser_port}"}, timeout=30)
    assert own.status_code == 200


def test_a_cross_site_form_post_does_not_run_the_model(studio, sample):
    """A plain HTML form on another site posting an empty body: before the fix it ran the model and pushed a
    frame to the live viewer."""
    before = httpx.get(studio.url + "/api/stats", timeout=30).json()["totals"]
    r = httpx.post(f"{studio.url}/api/samples/{sample}/predict", content=b"",
                   headers={"Origin": EVIL, "Content-Type": "application/x-www-form-urlencoded",
                            "Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate"}, timeout=60)
    _refused(r, 403, "foreign origin")
    assert httpx.get(studio.url + "/api/stats", timeout=30).json()["totals"] == before


def test_a_cross_site_subresource_is_refused(studio, sample):
    """``<img src=http://127.0.0.1:8000/api/samples/T/bev/map_pred.png>`` on another site sends no Origin, but
    the browser marks it ``Sec-Fetch-Site: cross-site``."""
    url = f"{studio.url}/api/samples/{sample}/bev/map_pred.png"
    r = httpx.get(url, headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors",
                                "Sec-Fetch-Dest": "image"}, timeout=120)
    _refused(r, 403, "cross-site")
    ok = httpx.get(url, headers={"Sec-Fetch-Site": "same-origin", "Sec-Fetch-Mode": "no-cors"}, timeout=300)
    assert ok.status_code == 200 and ok.content[:8] == b"\x89PNG\r\n\x1a\n"
    # a link followed from another site is a top-level navigation: the landing page opens
    nav = httpx.get(studio.url + "/", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate"},
                    timeout=30)
    assert nav.status_code == 200 and "BEVerse Studio" in nav.text


def test_the_offline_docs_pass_for_allowed_hosts(studio):
    page = httpx.get(studio.url + "/docs", timeout=30)
    assert page.status_code == 200
    assets = re.findall(r'(?:src|href)="(/[^"]+\.(?:js|css))"', page.text)
    for path in assets[:3]:
        assert httpx.get(studio.url + path, timeout=30).status_code == 200, path
    assert httpx.get(studio.url + "/openapi.json", timeout=30).status_code == 200


# -- viser ------------------------------------------------------------------------------------------------------

def test_viser_refuses_a_foreign_host(studio):
    reply = _raw(studio.viser_port, "GET / HTTP/1.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n")
    assert reply.startswith(b"HTTP/1.1 403"), reply[:200]
    assert b"is not allowed" in reply and b"<html" not in reply.lower()
    upgrade = _raw(studio.viser_port, "GET / HTTP/1.1\r\nHost: evil.example\r\nUpgrade: websocket\r\n"
                                      "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                                      f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n")
    assert upgrade.startswith(b"HTTP/1.1 403"), upgrade[:200]
    page = httpx.get(f"http://127.0.0.1:{studio.viser_port}/", timeout=30)
    assert page.status_code == 200 and "<html" in page.text.lower()


@pytest.mark.parametrize("origin", [EVIL, "null", "http://localhost.evil.example"])
def test_viser_refuses_a_websocket_from_a_foreign_origin(studio, origin):
    """Before the fix the upgrade was accepted and streamed the camera images to the foreign page."""
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        connect(f"ws://127.0.0.1:{studio.viser_port}", origin=origin, subprotocols=[SUBPROTOCOL],
                open_timeout=30)
    assert refused.value.response.status_code == 403
    assert b"foreign origin" in refused.value.response.body


def test_viser_serves_its_own_page_and_the_landing_page(studio):
    for origin in (f"http://127.0.0.1:{studio.viser_port}", studio.url, None):
        with connect(f"ws://127.0.0.1:{studio.viser_port}", origin=origin, subprotocols=[SUBPROTOCOL],
                     open_timeout=30) as ws:
            assert ws.recv(timeout=60)  # the scene / GUI messages start flowing


# -- the access token -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    api, vis = free_ports(2)
    with Serve("--port", str(api), "--viser-port", str(vis), "--no-rerun", "--require-token", "--recordings",
                str(tmp_path_factory.mktemp("tok") / "rec")).running() as srv:
        srv.viser_port = vis
        yield srv


def test_the_token_is_printed_as_a_url_and_required(guarded):
    token, base = guarded.token, guarded.url
    assert token and len(token) >= 24
    assert f"BEVerse Studio: {base}/?token={token}" in guarded.output
    assert f"viser 3D viewer: http://127.0.0.1:{guarded.viser_port}/?token={token}" in guarded.output
    for path in ("/api/health", "/", "/docs", "/openapi.json", "/api/scenes"):
        _refused(httpx.get(base + path, timeout=30), 401, "access token")
    _refused(httpx.get(base + "/api/health", headers={"Authorization": "Bearer wrong"}, timeout=30), 401)
    _refused(httpx.get(base + "/api/health?token=" + token[:-1], timeout=30), 401)
    assert httpx.get(base + "/api/health", headers={"Authorization": f"Bearer {token}"}, timeout=30).status_code \
        == 200
    assert httpx.get(base + "/api/health", headers={"X-Beverse-Token": token}, timeout=30).status_code == 200
    # opening the printed URL sets the cookie the rest of the pages (and viser, same host) then use
    landing = httpx.get(f"{base}/?token={token}", timeout=30)
    assert landing.status_code == 200
    cookie = landing.headers["set-cookie"]
    assert f"={token}" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    name = cookie.split("=", 1)[0]
    with httpx.Client(cookies={name: token}, timeout=30) as c:
        assert c.get(base + "/api/scenes").status_code == 200
        assert c.get(base + "/docs").status_code == 200
    # a foreign Host stays refused even with the token
    _refused(httpx.get(f"{base}/api/health?token={token}", headers={"Host": "evil.example"}, timeout=30), 403)


def test_viser_requires_the_token(guarded):
    token, vis = guarded.token, guarded.viser_port
    _refused(httpx.get(f"http://127.0.0.1:{vis}/", timeout=30), 401, "access token")
    page = httpx.get(f"http://127.0.0.1:{vis}/?token={token}", timeout=30)
    assert page.status_code == 200 and "<html" in page.text.lower()
    name = page.headers["set-cookie"].split("=", 1)[0]
    assert name == f"beverse_token_{guarded.url.rsplit(':', 1)[1]}"
    # the page's later requests carry the cookie, not the query (viser's client inlines its assets: index.html)
    assert httpx.get(f"http://127.0.0.1:{vis}/index.html", timeout=30).status_code == 401
    again = httpx.get(f"http://127.0.0.1:{vis}/index.html", cookies={name: token}, timeout=30)
    assert again.status_code == 200 and again.text == page.text
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        connect(f"ws://127.0.0.1:{vis}", subprotocols=[SUBPROTOCOL], open_timeout=30)
    assert refused.value.response.status_code == 401
    with connect(f"ws://127.0.0.1:{vis}", subprotocols=[SUBPROTOCOL], open_timeout=30,
                 additional_headers={"Cookie": f"{name}={token}"}) as ws:
        assert ws.recv(timeout=60)
    body = json.loads(refused.value.response.body)
    assert "access token" in body["detail"]
