"""The FastAPI application: JSON API under ``/api`` (OpenAPI at ``/docs``) and the landing page at ``/``.

Every model call is awaited on the studio's worker thread, so no request blocks the event loop. Domain errors map
to 4xx with a message (unknown token 404, bad camera / pixel / grid 422, a sample whose files are missing or corrupt
422 naming the file, a body over :data:`MAX_BODY_BYTES` 413, a full disk while recording 507); anything unexpected
is a 500 JSON reply and the server keeps running.
"""
from __future__ import annotations

import errno
import json
import logging
import math
import re
from typing import Any

import cv2
import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi_offline import FastAPIOffline
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

from beverse.config import CAMERA_NAMES
from app import schemas
from app.dataset_view import UnknownToken, UnusableSample
from app.grids import MAX_CELLS, MIN_CELLS_PER_AXIS, GridError, GridsUpdate, TaskGrid
from app.landing import landing_html
from app.offline_docs import confine_docs_pages
from app.recordings import QuotaExceeded, RecordingNotFound
from app.security import AccessGuard, AccessPolicy
from app.worker import BoundedPool, Busy, Cancelled, ClientGone
from app.session import UnknownCamera
from app.studio import Studio
from viewers.backend import FrameRequest
from viewers.bev_layers import forward_up
from viewers.depth import PixelOutsideImage
from viewers.frame import BevLayer

log = logging.getLogger("beverse.studio")
TITLE = "BEVerse Studio"
MAX_BODY_BYTES = 1 << 20
"""Largest request body accepted (the biggest real body, a predict with every task grid, is under 1 KiB)."""
DOCS_ASSETS_URL = "/docs-assets"  # Swagger UI / ReDoc scripts and styles, served from the installed package
MAX_ECHO_CHARS = 200
"""Validation errors echo at most this much of the offending input."""
MAX_MESSAGE_CHARS = 1000
"""No error message is longer than this."""
MAX_PENDING_RECORDINGS = 4
"""Recording requests admitted at once (one is written at a time; past this: 503)."""
MAX_PENDING_IMAGES = 32
"""PNG encodings admitted at once (2 threads; past this: 503)."""
MAX_ERRORS = 20
"""At most this many field errors are listed in one 422 reply."""
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


class InvalidRequest(ValueError):
    """A well-formed request asking for something out of range (422)."""

    def __str__(self) -> str:
        return str(self.args[0])


class LayerNotAvailable(LookupError):
    def __str__(self) -> str:
        return str(self.args[0])


class RecordingFailed(RuntimeError):
    """The recording could not be written (``status`` 507 when the disk is full)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status

    def __str__(self) -> str:
        return str(self.args[0])


def bounded(message: str) -> str:
    """``message`` with every quoted value cut to :data:`MAX_ECHO_CHARS` and the whole to
    :data:`MAX_MESSAGE_CHARS` (error messages echo request values: a 900 KB scene name must not come back)."""
    def cut(m: re.Match) -> str:
        q, body = m.group(1), m.group(2)
        return f"{q}{body[:MAX_ECHO_CHARS]}... ({len(body)} chars){q}"

    out = re.sub(r"(['\"])([^'\"]{%d,})\1" % (MAX_ECHO_CHARS + 1), cut, message)
    return out if len(out) <= MAX_MESSAGE_CHARS else out[:MAX_MESSAGE_CHARS] + f"... ({len(out)} chars)"


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": bounded(message)})


def _json_safe(obj: Any) -> Any:
    """``obj`` with non-finite floats as strings and long strings cut (a validation error echoes the input)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, str):
        return obj if len(obj) <= MAX_ECHO_CHARS else obj[:MAX_ECHO_CHARS] + f"... ({len(obj)} chars)"
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        out = [_json_safe(v) for v in obj[:20]]
        return out + [f"... ({len(obj)} items)"] if len(obj) > 20 else out
    return obj


def _validation_detail(exc: RequestValidationError) -> list[dict[str, Any]]:
    errors = []
    for e in exc.errors():
        e = dict(e)
        e.pop("url", None)
        if "input" in e:
            inp = e["input"]
            text = inp if isinstance(inp, (str, int, float, bool, type(None))) else None
            if text is None:  # a big object: a short JSON-ish echo only
                try:
                    text = json.dumps(jsonable_encoder(inp), default=str)[:MAX_ECHO_CHARS]
                except (TypeError, ValueError):
                    text = repr(inp)[:MAX_ECHO_CHARS]
            e["input"] = text
        errors.append(e)
    out = [_json_safe(e) for e in jsonable_encoder(errors[:MAX_ERRORS], custom_encoder={BaseException: str})]
    if len(errors) > MAX_ERRORS:
        out.append({"type": "too_many_errors", "loc": [], "msg": f"{len(errors) - MAX_ERRORS} more errors not shown"})
    return out


class BodySizeLimit:
    """ASGI middleware: refuse request bodies over ``max_bytes`` with 413, whether announced by Content-Length or
    streamed (chunked); the body is read at most ``max_bytes`` + one chunk far."""

    def __init__(self, app: Any, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def _refuse(self, send: Any, status: int, message: str) -> None:
        body = json.dumps({"detail": message}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None:
            try:
                announced = int(length)
            except ValueError:
                await self._refuse(send, 400, "invalid Content-Length header")
                return
            if announced > self.max_bytes:
                await self._refuse(send, 413, f"request body of {announced} bytes is over the limit of "
                                              f"{self.max_bytes} bytes")
                return
        chunks, size, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(send, 413, f"request body is over the limit of {self.max_bytes} bytes")
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        replay: dict | None = {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        async def replayed() -> dict:
            nonlocal replay
            if replay is not None:
                out, replay = replay, None
                return out
            return await receive()

        await self.app(scope, replayed, send)


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": schemas.ErrorOut, "description": text}
    for status, text in ((400, "malformed request body (not JSON text)"),
                         (404, "unknown token / layer / recording"),
                         (413, "request body too large"),
                         (503, "the model queue (or the recording / image pool) is full: retry after the "
                               "Retry-After header's seconds"),
                         (507, "the recordings folder is full (quota) or its disk is"),
                         (422, "invalid request (a list of field errors) or unusable sample / out-of-range value "
                               "(a message)"))}


CLIENT_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
CLIENT_QUERY = Query("api", pattern=CLIENT_PATTERN,
                     description="who asks: each API client has its own grids and its own rerun recording per scene "
                                 "(recording id <client>/<scene>); default 'api'")
GRIDS_CLIENT_QUERY = Query(None, pattern=CLIENT_PATTERN,
                           description="an API client's own grids; omitted: the studio default grids")


def create_app(studio: Studio, max_body_bytes: int = MAX_BODY_BYTES, policy: AccessPolicy | None = None,
               record_pending: int = MAX_PENDING_RECORDINGS, image_pending: int = MAX_PENDING_IMAGES) -> FastAPI:
    """The API of ``studio``; ``policy`` (default: loopback only) guards every request (Host, Origin, token)."""
    # /docs and /redoc from the Swagger UI / ReDoc assets packaged in fastapi-offline (no CDN: works offline)
    app = FastAPIOffline(title=TITLE, description="BEVerse (multi-camera BEV perception and prediction), live.",
                         responses=ERROR_RESPONSES, static_url=DOCS_ASSETS_URL)
    confine_docs_pages(app)
    # outermost first: access checks, then the body limit, then the per-request cancellation token
    app.add_middleware(ClientGone)
    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)
    app.add_middleware(AccessGuard, policy=policy if policy is not None else AccessPolicy.create())
    # recordings and PNG encoding on their own bounded pools: neither waits on nor starves asyncio's default pool
    record_pool = BoundedPool("recording", workers=1, max_pending=record_pending)
    image_pool = BoundedPool("image", workers=2, max_pending=image_pending)
    app.state.pools = {"recording": record_pool, "image": image_pool}

    @app.exception_handler(Busy)
    async def _busy(_: Request, exc: Busy) -> JSONResponse:
        return JSONResponse(status_code=503, content={"detail": str(exc)},
                            headers={"Retry-After": str(exc.retry_after)})

    @app.exception_handler(Cancelled)
    async def _cancelled(_: Request, exc: Cancelled) -> JSONResponse:
        return _error(499, f"cancelled: {exc}")  # the client is gone: nobody reads this

    @app.exception_handler(QuotaExceeded)
    async def _quota(_: Request, exc: QuotaExceeded) -> JSONResponse:
        return _error(507, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _validation_detail(exc)})

    @app.exception_handler(UnusableSample)
    async def _unusable(_: Request, exc: UnusableSample) -> JSONResponse:
        return _error(422, str(exc))

    @app.exception_handler(RecordingFailed)
    async def _recording_failed(_: Request, exc: RecordingFailed) -> JSONResponse:
        return _error(exc.status, str(exc))

    @app.exception_handler(UnknownToken)
    async def _unknown(_: Request, exc: UnknownToken) -> JSONResponse:
        return _error(404, str(exc))

    @app.exception_handler(RecordingNotFound)
    async def _no_recording(_: Request, exc: RecordingNotFound) -> JSONResponse:
        return _error(404, str(exc))

    @app.exception_handler(LayerNotAvailable)
    async def _no_layer(_: Request, exc: LayerNotAvailable) -> JSONResponse:
        return _error(404, str(exc))

    @app.exception_handler(UnknownCamera)
    async def _camera(_: Request, exc: UnknownCamera) -> JSONResponse:
        return _error(422, str(exc))

    @app.exception_handler(PixelOutsideImage)
    async def _pixel(_: Request, exc: PixelOutsideImage) -> JSONResponse:
        return _error(422, str(exc))

    @app.exception_handler(InvalidRequest)
    async def _invalid(_: Request, exc: InvalidRequest) -> JSONResponse:
        return _error(422, str(exc))

    @app.exception_handler(GridError)
    async def _grid(_: Request, exc: GridError) -> JSONResponse:
        return _error(422, str(exc))

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("request failed")
        return _error(500, f"internal error: {type(exc).__name__}: {exc}")

    def request_grids(grids: dict[str, TaskGrid] | None, client: str) -> dict:
        """The client's grids with a request body's overrides (checked by the studio's one grid check)."""
        return {**studio.grids(client), **studio.check_grids(dict(grids or {}))}

    # -- pages ------------------------------------------------------------------------------------------------
    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def landing() -> HTMLResponse:
        return HTMLResponse(landing_html(TITLE, studio.status_line(), studio.scenes(), studio.links.viser,
                                         studio.links.rerun, studio.links.problems))

    # -- API --------------------------------------------------------------------------------------------------
    @app.get("/api/health", response_model=schemas.Health)
    async def health() -> schemas.Health:
        s = studio.session
        return schemas.Health(status="ok", model=s.model.cfg.name, tasks=list(s.tasks),
                              random_weights=s.random_weights, checkpoint=s.checkpoint, dataset=studio.dataset_label,
                              viewers={"viser": studio.links.viser, "rerun": studio.links.rerun},
                              viewer_problems=dict(studio.links.problems), queue=studio.worker.stats())

    @app.get("/api/stats")
    async def stats() -> dict:
        # read directly, not queued on the model worker: monitoring must answer while the model is busy (the
        # counters and cache statistics are plain numbers the worker updates in place)
        return studio.session.stats()

    @app.get("/api/scenes", response_model=list[schemas.SceneOut])
    async def scenes() -> list[schemas.SceneOut]:
        return [schemas.SceneOut(name=s.name, token=s.token, sample_count=len(s.sample_tokens))
                for s in studio.scenes()]

    @app.get("/api/scenes/{token}/samples", response_model=list[schemas.SampleOut])
    async def samples(token: str) -> list[schemas.SampleOut]:
        scene = studio.session.data.scene(token)
        return [schemas.SampleOut(token=t, index=i, scene_token=scene.token)
                for i, t in enumerate(scene.sample_tokens)]

    @app.post("/api/samples/{token}/predict", response_model=schemas.PredictResponse)
    async def predict(token: str, body: schemas.PredictRequest | None = None,
                      client: str = CLIENT_QUERY) -> schemas.PredictResponse:
        body = body or schemas.PredictRequest()
        studio.session.data.locate(token)
        request = FrameRequest.with_grids(request_grids(body.grids, client), body.align, body.temporal)
        r = await studio.predict(token, request, client, body.score_threshold)
        return schemas.predict_out(r.frame, body.score_threshold, r.timings, r.work, r.totals, r.cache)

    @app.get("/api/samples/{token}/depth", response_model=schemas.DepthOut)
    async def depth(token: str, camera: str = Query("CAM_FRONT", description=", ".join(CAMERA_NAMES)),
                    u: float = Query(..., description="network-input column, pixels"),
                    v: float = Query(..., description="network-input row, pixels")) -> schemas.DepthOut:
        studio.session.data.locate(token)
        return schemas.depth_out(await studio.depth(token, camera, u, v))

    @app.get("/api/grids", response_model=schemas.GridsOut)
    async def get_grids(client: str | None = GRIDS_CLIENT_QUERY) -> schemas.GridsOut:
        """The studio default grids (what a new viser tab and a new API client start from), or with ``client``
        that API client's grids."""
        return grids_out(client)

    @app.put("/api/grids", response_model=schemas.GridsOut)
    async def put_grids(body: GridsUpdate, client: str | None = GRIDS_CLIENT_QUERY) -> schemas.GridsOut:
        """Without ``client``: set the studio default grids (new viser tabs and API clients without grids of their
        own start from them; open tabs keep theirs). With ``client``: set only that API client's grids."""
        studio.set_grids(dict(body.grids), reset=body.reset, client=client)
        return grids_out(client)

    def grids_out(client: str | None) -> schemas.GridsOut:
        trained, current = studio.session.trained_grids(), studio.grids(client)
        return schemas.GridsOut(
            tasks={t: schemas.GridOut(grid=TaskGrid.of(current[t]), trained=TaskGrid.of(trained[t]),
                                      shape=list(current[t].shape)) for t in trained},
            bev_extent=TaskGrid.of(studio.session.bev_grid), max_cells=MAX_CELLS,
            min_cells_per_axis=MIN_CELLS_PER_AXIS)

    @app.get("/api/samples/{token}/bev/{layer}.png", responses={200: {"content": {"image/png": {}}}},
             response_class=Response)
    async def bev_png(token: str, layer: str,
                      t: int = Query(0, ge=0, description="horizon step (motion) or input frame (feature norm)"),
                      align: bool = True, temporal: bool = True, client: str = CLIENT_QUERY) -> Response:
        """A BEV layer as PNG (the client's grids), ego forward at the top and ego left on the left."""
        studio.session.data.locate(token)
        try:
            kind = BevLayer(layer)
        except ValueError:
            raise LayerNotAvailable(f"unknown layer {layer!r}; layers are "
                                    f"{', '.join(l.value for l in BevLayer)}") from None
        r = await studio.predict(token, studio.default_request(align, temporal, client), client)
        img = r.frame.bev.get(kind)
        if img is None:
            raise LayerNotAvailable(f"layer {layer!r} is not available for this model / sample")
        if t >= len(img.images):
            raise InvalidRequest(f"t={t} is out of range: layer {layer!r} has steps 0..{len(img.images) - 1}")
        png = await image_pool.run(_png, forward_up(img.at(t)))
        return Response(png, media_type="image/png")

    @app.post("/api/recordings", response_model=schemas.RecordingOut, status_code=201)
    async def create_recording(body: schemas.RecordingRequest) -> schemas.RecordingOut:
        scene = studio.session.data.scene(body.scene)
        n = len(scene.sample_tokens)
        stop = n if body.stop is None else body.stop
        if not (body.start < stop <= n):
            raise InvalidRequest(f"sample range {body.start}:{stop} is not inside the scene's 0:{n}")
        tokens = list(scene.sample_tokens[body.start:stop])
        request = studio.default_request(body.align, body.temporal)
        studio.recordings.check_quota()
        try:
            path = await record_pool.run(studio.record, tokens, scene.name, body.start, stop, request)
        except OSError as exc:  # nothing is left under the final name (atomic write)
            if exc.errno in DISK_FULL_ERRNOS:
                raise RecordingFailed(507, f"the recording was not written: the disk of the recordings folder is "
                                           f"full ({exc.strerror})") from None
            raise RecordingFailed(500, f"the recording was not written: {exc.strerror or exc}") from None
        size = path.stat().st_size
        studio.recordings.admit(path)
        return schemas.RecordingOut(name=path.name, url=f"/api/recordings/{path.name}", frames=len(tokens),
                                    bytes=size)

    @app.get("/api/recordings", response_model=list[str])
    async def list_recordings() -> list[str]:
        return [p.name for p in studio.recordings.list()]

    @app.get("/api/recordings/{name}", response_class=FileResponse)
    async def get_recording(name: str) -> FileResponse:
        path = studio.recordings.resolve(name)
        return FileResponse(path, media_type="application/octet-stream", filename=path.name)

    @app.delete("/api/recordings/{name}", status_code=204, response_class=Response)
    async def delete_recording(name: str) -> Response:
        """Remove a recording (frees its bytes of the recordings quota)."""
        studio.recordings.delete(name)
        return Response(status_code=204)

    return app


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    return buf.tobytes()
