"""The tap-to-navigate web server: a FastAPI app over vpnav.app.service, and the page's static files.

Endpoints (JSON unless said otherwise; every error is a 4xx or 5xx JSON object {"error": "one line"}):

| method, path | what |
|---|---|
| GET `/` | the page (static/index.html; static/app.js and static/style.css under `/static/`) |
| GET `/api/info` | settings offered (and why one is not), agents and prompt size per setting, limits |
| GET `/api/scans` | the scans and their floors |
| GET `/api/scans/{scan}` | the settings it offers, each floor's map size and the viewpoints discrete taps snap to |
| GET `/api/scans/{scan}/floors/{floor}/map.png` | the floor map (PNG) |
| POST `/api/prompt` | {scan, setting, taps: [{floor, u, v}]} -> the snapped taps, the prompt images (PNG data URLs) |
| POST `/api/navigate` | {scan, setting, taps, agent, max_steps} -> the navigation's events, a JSON object a line |
| POST `/api/export` | {scan, setting, taps} -> the route saved as an episode of the collect folder |

`setting` is "discrete" (the default: taps snap to viewpoints) or "continuous" (taps stay free points on the
walkable area; see vpnav.app.service). `max_steps` bounds the moves (discrete, default 15) or the low-level
actions (continuous, default `Limits.actions`).

Handlers are plain functions, so FastAPI runs them in its thread pool, and a navigation's events come from a
generator that the response reads in that pool too: a slow agent never blocks the event loop, so map and prompt
requests keep being answered. Request bodies are bounded (`Limits.body_bytes`), and so are taps, steps, seconds
and the navigations running at once.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import socket
import threading
import time
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from vpnav.app.continuous import ContinuousRoute
from vpnav.app.service import DISCRETE, SETTINGS, AnyRoute, NotFoundError, TapService
from vpnav.data.prompts import PromptImage
from vpnav.errors import LONG_VALUE, VpnavError, shorten

LOG = logging.getLogger(__name__)
STATIC_DIR = Path(str(resources.files("vpnav.app") / "static"))
MAX_ID_LENGTH = 200
MAX_FLOOR = 1000


class Tap(BaseModel):
    """One tap on a floor map: the floor and the map pixel (u right, v down)."""

    model_config = ConfigDict(extra="forbid")
    floor: Annotated[int, Field(ge=0, le=MAX_FLOOR)]
    u: Annotated[float, Field(allow_inf_nan=False)]
    v: Annotated[float, Field(allow_inf_nan=False)]


class RouteRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scan: Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH)]
    taps: list[Tap]
    setting: Annotated[str, Field(max_length=MAX_ID_LENGTH)] = DISCRETE


class NavigateRequest(RouteRequest):
    agent: Annotated[str, Field(max_length=MAX_ID_LENGTH)] = "follower"
    max_steps: Annotated[int | None, Field(ge=1)] = None


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


class BodyLimit:
    """ASGI middleware: a request body above `limit` bytes gets 413 before the app sees it."""

    def __init__(self, app: ASGIApp, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        too_large = error(413, f"request body larger than {self.limit} bytes")
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.limit):
            await too_large(scope, receive, send)
            return
        chunks, size, message = [], 0, await receive()
        while message["type"] == "http.request":
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.limit:
                await too_large(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
            message = await receive()
        if message["type"] != "http.request":  # the client left before sending its body
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        await self.app(scope, replay, send)


def png_data_url(prompt: PromptImage) -> str:
    ok, png = cv2.imencode(".png", cv2.cvtColor(prompt.image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise VpnavError("cannot encode a prompt image")
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode()


def route_json(service: TapService, route: AnyRoute) -> dict:
    """A route as the page draws it: the waypoints the taps snapped to with their map positions (viewpoints, or
    points on the walkable area with the tap each comes from and how far it moved onto it), the prompt images."""
    if isinstance(route, ContinuousRoute):
        snapped = [{"floor": f, "u": round(u, 2), "v": round(v, 2), "position": np.round(point, 3).tolist(), "tap": tap,
                    "moved": round(moved, 3)}
                   for (f, (u, v)), point, tap, moved in zip(route.waypoints, route.points, route.sources, route.moved,
                                                             strict=True)]
        path: list = []
    else:
        snapped = [{"viewpoint": vp, "floor": p[0], "u": p[1], "v": p[2]}
                   for vp in route.snapped if (p := service.pixel(route.scan, vp)) is not None]
        path = list(route.path)
    return {"scan": route.scan, "setting": route.setting, "snapped": snapped, "path": path,
            "prompts": [{"floor": p.floor, "image": png_data_url(p)} for p in route.prompts],
            "complete": route.complete}


router = APIRouter()


def service_of(request: Request) -> TapService:
    return request.app.state.service


Service = Annotated[TapService, Depends(service_of)]


def route_of(service: TapService, request: RouteRequest) -> AnyRoute:
    return service.route(request.scan, [(t.floor, (t.u, t.v)) for t in request.taps], request.setting)


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html")


@router.get("/api/info")
def info(service: Service) -> dict:
    limits = service.limits
    return {"settings": list(service.settings), "known": list(SETTINGS), "setting": DISCRETE,
            "pending": service.pending, "agents": {s: service.agents(s) for s in service.settings},
            "prompt_size": {s: service.prompt_sizes[s] for s in service.settings},
            "collect": service.collection is not None,
            "limits": {"taps": limits.taps, "steps": limits.steps, "actions": limits.actions,
                       "seconds": limits.seconds}}


@router.get("/api/scans")
def scans(service: Service) -> list[dict]:
    return [{"scan": scan, "floors": list(floors)} for scan, floors in service.floors.items()]


@router.get("/api/scans/{scan}")
def scan_info(service: Service, scan: str) -> dict:
    return service.scan_info(scan)


@router.get("/api/scans/{scan}/floors/{floor}/map.png")
def floor_map(service: Service, scan: str, floor: int) -> Response:
    return Response(service.map_png(scan, floor), media_type="image/png", headers={"Cache-Control": "max-age=3600"})


@router.post("/api/prompt")
def prompt(service: Service, request: RouteRequest) -> dict:
    return route_json(service, route_of(service, request))


@router.post("/api/navigate")
def navigate(service: Service, request: NavigateRequest) -> Response:
    if service.running() >= service.limits.navigations:
        return error(429, f"{service.limits.navigations} navigations are running, the most this server runs at once")
    events = service.navigate(route_of(service, request), request.agent, request.max_steps)
    return StreamingResponse((json.dumps(event) + "\n" for event in events), media_type="application/x-ndjson")


@router.post("/api/export")
def export(service: Service, request: RouteRequest) -> dict:
    return service.export(route_of(service, request))


async def not_found(request: Request, e: Exception) -> JSONResponse:
    return error(404, str(e))


async def bad_request(request: Request, e: Exception) -> JSONResponse:
    return error(400, str(e))


async def invalid(request: Request, e: Exception) -> JSONResponse:
    assert isinstance(e, RequestValidationError)
    problems = [f"{'.'.join(str(p) for p in item['loc'][1:]) or 'body'}: {item['msg']}" for item in e.errors()]
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    return error(422, shorten(problems[0], LONG_VALUE) + more if problems else "invalid request")


async def http_error(request: Request, e: Exception) -> JSONResponse:
    assert isinstance(e, HTTPException)
    return error(e.status_code, str(e.detail))


async def internal_error(request: Request, e: Exception) -> JSONResponse:
    LOG.exception("%s %s failed", request.method, request.url.path, exc_info=e)
    return error(500, f"internal error ({type(e).__name__}); the server keeps running")


def create_app(service: TapService) -> FastAPI:
    """The app serving `service` (built once, at start: it holds the loaded data and model)."""
    app = FastAPI(title="vpnav tap-to-navigate", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.service = service
    app.include_router(router)
    for kind, handler in ((NotFoundError, not_found), (VpnavError, bad_request), (RequestValidationError, invalid),
                          (HTTPException, http_error), (Exception, internal_error)):
        app.add_exception_handler(kind, handler)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.add_middleware(BodyLimit, limit=service.limits.body_bytes)
    return app


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def background_server(app: Any, host: str = "127.0.0.1", port: int | None = None,
                      timeout: float = 20.0) -> Iterator[str]:
    """Run `app` under uvicorn in a thread; yields its base URL once it accepts connections, stops it after."""
    import uvicorn

    port = port or free_port(host)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            raise VpnavError(f"the server did not start on {host}:{port}")
        time.sleep(0.02)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout)
