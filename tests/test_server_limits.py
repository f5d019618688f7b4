"""Load shedding and bounds of a real ``beverse serve`` process on 127.0.0.1 (sample_data, nano, viewers off,
``--max-queue 2``, an 8 MiB recordings quota; a 4-keyframe recording is ~2.6 MiB): the model queue is bounded
(503 + ``Retry-After``), cached answers never wait behind model work, abandoned predicts and recordings are cancelled, recordings cannot starve the image
encoding, the recordings folder has a quota (507) and a DELETE, and no reply echoes a huge input (issue 14, items
3 to 6)."""
from __future__ import annotations

import asyncio
import time

import httpx
import pytest

from test_server_lifecycle import Serve, free_ports

QUOTA_MB = 8


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    (api,) = free_ports(1)
    rec = tmp_path_factory.mktemp("limits") / "rec"
    with Serve("--port", str(api), "--no-viser", "--no-rerun", "--max-queue", "2", "--recordings", str(rec),
                "--recordings-quota-mb", str(QUOTA_MB), "--cache-mb", "512").running() as srv:
        srv.recordings = rec
        yield srv


@pytest.fixture(scope="module")
def tokens(served):
    """Sample tokens of every scene, scene by scene (distinct ones are uncached work)."""
    out = []
    for scene in httpx.get(served.url + "/api/scenes", timeout=30).json():
        out += [s["token"] for s in httpx.get(f"{served.url}/api/scenes/{scene['token']}/samples",
                                              timeout=30).json()]
    return out


@pytest.fixture(scope="module")
def scenes(served):
    return httpx.get(served.url + "/api/scenes", timeout=30).json()


def _queue(served) -> dict:
    return httpx.get(served.url + "/api/health", timeout=30).json()["queue"]


def _wait_idle(served, timeout: float = 300) -> dict:
    t0 = time.monotonic()
    while True:
        q = _queue(served)
        if q["pending"] == 0:
            return q
        assert time.monotonic() - t0 < timeout, q
        time.sleep(0.2)


async def _predicts(url: str, tokens: list[str], timeout: float | httpx.Timeout | None = 600
                    ) -> list[httpx.Response | Exception]:
    async with httpx.AsyncClient(base_url=url, timeout=timeout) as c:
        return await asyncio.gather(*(c.post(f"/api/samples/{t}/predict", json={}) for t in tokens),
                                    return_exceptions=True)


def test_the_model_queue_is_bounded(served, tokens):
    """8 uncached predicts at once against a queue of 2: the rest are shed at once with 503 + Retry-After
    (before the fix all 8 queued, and a 9th, cached request waited behind them)."""
    _wait_idle(served)
    t0 = time.monotonic()
    replies = asyncio.run(_predicts(served.url, tokens[40:48]))
    statuses = sorted(r.status_code for r in replies)
    assert statuses.count(200) >= 2 and statuses.count(503) >= 4, statuses
    assert set(statuses) <= {200, 503}, statuses
    for r in replies:
        if r.status_code == 503:
            assert int(r.headers["retry-after"]) >= 1
            assert "busy" in r.json()["detail"] and "limit is 2" in r.json()["detail"]
    assert _queue(served)["rejected"] >= 4
    assert time.monotonic() - t0 < 300


def test_cached_answers_never_wait_behind_model_work(served, tokens):
    """A cached predict and a cached PNG answer while two uncached predicts hold the model: the cached ones go in
    while the model queue is observed non-empty and come back before it has drained. On a fast CPU (bf16 on AMX)
    an uncached nano predict takes ~0.1 s, so the overlap is observed by polling, not assumed after a fixed sleep,
    and a try whose busy work ended before the cached answers came back is repeated with other uncached samples."""
    cached = tokens[2]
    assert httpx.post(f"{served.url}/api/samples/{cached}/predict", json={}, timeout=300).status_code == 200
    assert httpx.get(f"{served.url}/api/samples/{cached}/bev/map_pred.png", timeout=300).status_code == 200

    async def scenario(busy_tokens: list[str]) -> tuple[bool, float, float, list]:
        async with httpx.AsyncClient(base_url=served.url, timeout=600) as c:
            busy = [asyncio.ensure_future(c.post(f"/api/samples/{t}/predict", json={})) for t in busy_tokens]
            t0 = time.monotonic()
            while (await c.get("/api/health")).json()["queue"]["pending"] == 0:
                assert time.monotonic() - t0 < 60, "the busy work never queued"
                if all(f.done() for f in busy):  # done before it was seen: this try shows nothing
                    return False, 0.0, 0.0, await asyncio.gather(*busy)
                await asyncio.sleep(0.005)
            t0 = time.monotonic()
            r = await c.post(f"/api/samples/{cached}/predict", json={})
            t_predict = time.monotonic() - t0
            assert r.status_code == 200 and r.json()["work"]["images_encoded"] == 0
            t0 = time.monotonic()
            png = await c.get(f"/api/samples/{cached}/bev/map_pred.png")
            t_png = time.monotonic() - t0
            assert png.status_code == 200
            overlapped = (await c.get("/api/health")).json()["queue"]["pending"] > 0
            return overlapped, t_predict, t_png, await asyncio.gather(*busy)

    # pairs of uncached samples from two different scenes (no shared past frames): each try is cold work
    for attempt, (a, b) in enumerate([(80, 120), (84, 124), (88, 128), (92, 132), (96, 136)]):
        _wait_idle(served)
        overlapped, t_predict, t_png, busy = asyncio.run(scenario([tokens[a], tokens[b]]))
        assert all(r.status_code == 200 for r in busy)
        print(f"\ntry {attempt}: cached predict {t_predict * 1e3:.0f} ms, cached PNG {t_png * 1e3:.0f} ms, "
              f"model still busy afterwards: {overlapped}")
        assert t_predict < 1.0 and t_png < 2.0, (t_predict, t_png)
        if overlapped:
            break
    assert overlapped, "the busy work always ended before the cached answers came back: nothing was shown"


def test_abandoned_predicts_are_cancelled(served, tokens):
    """Clients that give up after 0.1 s: their work is dropped from the queue or stopped at the next stage
    boundary (before the fix all of it ran to the end)."""
    before = _wait_idle(served)
    # connect and send at leisure, give up 0.1 s into the wait for the answer
    replies = asyncio.run(_predicts(served.url, tokens[100:102], timeout=httpx.Timeout(30.0, read=0.1)))
    assert all(isinstance(r, httpx.TimeoutException) for r in replies), replies
    t0 = time.monotonic()
    after = _wait_idle(served)
    assert after["cancelled"] - before["cancelled"] >= 1, (before, after)
    # the queue drained early; the next request is served normally
    assert time.monotonic() - t0 < 60
    assert httpx.post(f"{served.url}/api/samples/{tokens[3]}/predict", json={}, timeout=300).status_code == 200


def test_an_abandoned_recording_stops_and_leaves_nothing(served, scenes):
    """A 35-keyframe recording whose client leaves after 1 s stops at its next keyframe (before the fix it ran to
    the end, 4 s after the client had gone, and was kept)."""
    before = _wait_idle(served)
    with pytest.raises(httpx.TimeoutException):
        httpx.post(served.url + "/api/recordings", json={"scene": scenes[3]["name"], "start": 5, "stop": 40},
                   timeout=httpx.Timeout(30.0, read=1.0))
    t0 = time.monotonic()
    while _queue(served)["cancelled"] == before["cancelled"]:  # recordings run on their own pool, not the queue
        assert time.monotonic() - t0 < 60, ("the recording was not cancelled", served.output[-3000:])
        time.sleep(0.2)
    print(f"\nrecording cancelled {time.monotonic() - t0:.2f} s after its client left")
    time.sleep(1.0)
    assert httpx.get(served.url + "/api/recordings", timeout=30).json() == []
    assert not list(served.recordings.glob("*.tmp")), list(served.recordings.iterdir())


def test_recordings_do_not_starve_the_image_encoding(served, tokens, scenes):
    """8 recordings at once and a cached BEV PNG: the recordings run on their own pool of 1 (4 admitted, the rest
    503), the PNG on the image pool (before the fix: 8.96 s behind the recordings on asyncio's default pool)."""
    cached = tokens[2]
    assert httpx.get(f"{served.url}/api/samples/{cached}/bev/map_gt.png", timeout=300).status_code == 200
    _wait_idle(served)

    async def scenario() -> tuple[float, list]:
        async with httpx.AsyncClient(base_url=served.url, timeout=900) as c:
            recs = [asyncio.ensure_future(c.post("/api/recordings",
                                                 json={"scene": scenes[0]["name"], "start": 2, "stop": 3}))
                    for _ in range(8)]
            await asyncio.sleep(0.3)
            t0 = time.monotonic()
            png = await c.get(f"/api/samples/{cached}/bev/map_gt.png")
            elapsed = time.monotonic() - t0
            assert png.status_code == 200
            return elapsed, await asyncio.gather(*recs)

    elapsed, recs = asyncio.run(scenario())
    statuses = sorted(r.status_code for r in recs)
    assert statuses.count(503) >= 3 and set(statuses) <= {201, 503, 507}, statuses
    assert all(int(r.headers["retry-after"]) >= 1 for r in recs if r.status_code == 503)
    print(f"\ncached PNG {elapsed * 1e3:.0f} ms during 8 recordings ({statuses})")
    assert elapsed < 2.0
    for name in httpx.get(served.url + "/api/recordings", timeout=30).json():
        assert httpx.delete(f"{served.url}/api/recordings/{name}", timeout=30).status_code == 204


def test_the_recordings_quota_and_delete(served, scenes):
    made, refused = [], None
    for _ in range(40):
        r = httpx.post(served.url + "/api/recordings", json={"scene": scenes[1]["name"], "start": 4, "stop": 8},
                       timeout=900)
        if r.status_code == 507:
            refused = r
            break
        assert r.status_code == 201, r.text
        made.append(r.json()["name"])
    assert refused is not None and made, "the quota was never reached"
    assert "quota" in refused.json()["detail"] and "--recordings-quota-mb" in refused.json()["detail"]
    used = sum(p.stat().st_size for p in served.recordings.iterdir() if p.is_file())
    assert used <= QUOTA_MB * 2 ** 20, used
    assert httpx.get(served.url + "/api/recordings", timeout=30).json() == sorted(made)
    # DELETE frees room; traversal and unknown names are 404, nothing outside is touched
    for bad in ("..%2f..%2fetc%2fpasswd", "nope.rrd", "..", "%2e%2e%2fx.rrd"):
        assert httpx.delete(f"{served.url}/api/recordings/{bad}", timeout=30).status_code in (404, 405), bad
    victim = made.pop()
    assert httpx.delete(f"{served.url}/api/recordings/{victim}", timeout=30).status_code == 204
    assert httpx.get(f"{served.url}/api/recordings/{victim}", timeout=30).status_code == 404
    assert httpx.delete(f"{served.url}/api/recordings/{victim}", timeout=30).status_code == 404
    again = httpx.post(served.url + "/api/recordings", json={"scene": scenes[1]["name"], "start": 4, "stop": 5},
                       timeout=900)
    assert again.status_code == 201, again.text
    for name in made + [again.json()["name"]]:
        assert httpx.delete(f"{served.url}/api/recordings/{name}", timeout=30).status_code == 204
    assert httpx.get(served.url + "/api/recordings", timeout=30).json() == []


@pytest.mark.parametrize("case", ["scene-900k", "token-8k", "camera-8k", "task-300k", "layer-8k"])
def test_no_reply_echoes_a_huge_input(served, tokens, case):
    """Before the fix a 900 KB scene name came back as a 900 KB error body."""
    url = served.url
    if case == "scene-900k":
        r = httpx.post(url + "/api/recordings", json={"scene": "A" * 900_000}, timeout=60)
        status = 404
    elif case == "token-8k":  # (URLs: uvicorn refuses request heads over 16 KiB itself)
        r = httpx.get(f"{url}/api/scenes/{'B' * 8_000}/samples", timeout=60)
        status = 404
    elif case == "camera-8k":
        r = httpx.get(f"{url}/api/samples/{tokens[2]}/depth", params={"camera": "C" * 8_000, "u": 1, "v": 1},
                      timeout=60)
        status = 422
    elif case == "task-300k":
        r = httpx.put(url + "/api/grids", json={"grids": {"T" * 300_000: {"x": {"min": 0, "max": 1, "step": 1},
                                                                             "y": {"min": 0, "max": 1,
                                                                                   "step": 1}}}}, timeout=60)
        status = 422
    else:
        r = httpx.get(f"{url}/api/samples/{tokens[2]}/bev/{'L' * 8_000}.png", timeout=300)
        status = 404
    assert r.status_code == status, (r.status_code, r.text[:300])
    assert len(r.content) < 3000, len(r.content)
    assert "chars" in r.text  # says how long the cut value was
