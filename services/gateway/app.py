"""The REST gateway (FastAPI): goal images in, target poses and paths out. It talks to the services
only over the bus (:class:`services.gateway.bus.Bus`).

Design choice for long requests: ``POST /v1/maps/{map_id}/goals`` is **synchronous**. Localization
answers in about a second on a ready map (training happens once per map, in the background, before a
map is ready), so a job queue would only add a second round trip; a request that outlives
``localize_timeout_s`` gets a 503 with a reason, never a hang.

Every error is a JSON body ``{"error": {"code": ..., "reason": ...}}`` with a 4xx/5xx status.
"""


import logging
import re
import secrets
import time
import uuid
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
from fastapi import Depends, FastAPI, File, Form, Path as PathParam, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.gateway.bus import Bus
from services.gateway.config import GatewaySettings
from services.gateway.limits import BodyLimit
from services.gateway.uploads import DecodeSlots, UploadError, decode_goal_image
from shared import codec, geometry, keys
from shared.exif import exif_hfov_deg
from shared.fsutil import atomic_write_bytes
from shared.messages import (
    HFOV_RANGE_DEG, Empty, ErrorCode, ExploreCommand, ExploreStatus, GaussianSet, GoalQuery, ImageReply, ImageRequest, MapInfo,
    MapList, MapRequest, NavigateCommand, NavigateStatus, PlannedPath, PlanRequest, Pose, RobotState, TargetEstimate,
)
from shared.runtime import RemoteError, ServiceTimeout, Unserved

log = logging.getLogger("gsm.gateway")
MAP_ID = r"^[a-z0-9][a-z0-9_.-]{0,63}$"
HTTP_OF: dict[ErrorCode, int] = {
    ErrorCode.bad_request: 400, ErrorCode.malformed: 400, ErrorCode.unsupported_encoding: 415,
    ErrorCode.too_large: 413, ErrorCode.not_found: 404, ErrorCode.not_ready: 409,
    ErrorCode.unknown_category: 422, ErrorCode.unreadable_image: 422, ErrorCode.unreachable: 422,
    ErrorCode.timeout: 503, ErrorCode.unavailable: 503, ErrorCode.shutting_down: 503, ErrorCode.internal: 502,
}


class ApiError(Exception):
    def __init__(self, status: int, code: str, reason: str):
        super().__init__(reason)
        self.status, self.code, self.reason = status, code, reason


class ErrorBody(BaseModel):
    code: str
    reason: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    ready: bool
    alive: dict[str, list[str]] = Field(description="live instances per service")
    missing: list[str]
    unhealthy: dict[str, str] = Field(default_factory=dict,
                                      description="why an instance ('service/instance') says it is unhealthy")


class GoalResponse(BaseModel):
    estimate: TargetEstimate
    path: PlannedPath | None = None
    path_error: ErrorBody | None = Field(None, description="why no path came with the estimate")
    timings_ms: dict[str, float]


ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorResponse} for s in (400, 401, 404, 409, 413, 415, 422, 502, 503)
}


def _load_or_create_key(data_dir: Path) -> str:
    """The generated API key (created once, mode 0600) used when no keys are configured."""
    path = data_dir / "gateway" / "api_key"
    if path.exists():
        return path.read_text().strip()
    key = secrets.token_urlsafe(32)
    atomic_write_bytes(path, key.encode(), mode=0o600)  # 0600 from its creation: never readable by others
    log.warning("no GSM_GATEWAY_API_KEYS configured: generated a key", extra={"key_file": str(path)})
    return key


def _operation_id(route: APIRoute) -> str:
    return route.name  # stable: the function name, never the path


def create_app(settings: GatewaySettings, bus: Bus, data_dir: Path) -> FastAPI:
    app = FastAPI(
        title="GauScoreMap gateway", version="1.0.0",
        description="Send a goal image, get the goal camera's pose, the target object's position and a path.",
        generate_unique_id_function=_operation_id,
    )
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type"])
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    # Compared as bytes: compare_digest refuses str with non-ASCII characters (a header may hold any).
    accepted = [k.get_secret_value().encode() for k in settings.api_keys] or [_load_or_create_key(data_dir).encode()]
    slots = DecodeSlots(settings.max_concurrent_decodes, settings.decode_wait_s)
    scrub = _path_scrubber(data_dir)
    header_key = APIKeyHeader(name="X-API-Key", auto_error=False)
    bearer = HTTPBearer(auto_error=False)

    def require_key(
        x_api_key: Annotated[str | None, Depends(header_key)],
        cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    ) -> None:
        given = (x_api_key or (cred.credentials if cred else None) or "").encode("utf-8", "surrogateescape")
        if not given or not any(secrets.compare_digest(given, k) for k in accepted):
            raise ApiError(401, "unauthorized", "a valid X-API-Key header or Bearer token is required")

    auth = [Depends(require_key)]

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse({"error": {"code": exc.code, "reason": scrub(exc.reason)}}, status_code=exc.status,
                            headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        reason = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errs[:5])
        return JSONResponse({"error": {"code": "bad_request", "reason": reason}}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return JSONResponse({"error": {"code": code, "reason": str(exc.detail)}}, status_code=exc.status_code)

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error in gateway")
        return JSONResponse({"error": {"code": "internal", "reason": type(exc).__name__}}, status_code=500)

    def call(key_expr: str, request: Any, reply_type: type, timeout: float, what: str, idempotent: bool = False,
             map_id: str | None = None) -> Any:
        """One bus query as an HTTP answer. An idempotent query whose replica vanished mid-request (the
        query ends early without a reply) is sent again, within the same deadline, to a live replica.
        A query on ``map_id`` that no instance of a running ``what`` serves is a 404 (services that hold
        one map each declare only that map's keys)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                return bus.query(key_expr, request, reply_type, max(0.1, left))
            except RemoteError as exc:
                r = exc.reply
                if idempotent and r.code == ErrorCode.shutting_down and deadline - time.monotonic() > 0.5:
                    continue
                raise ApiError(HTTP_OF.get(r.code, 502), r.code.value, f"{r.service or what}: {r.reason}") from None
            except ServiceTimeout as exc:
                if idempotent and deadline - time.monotonic() > 0.5:
                    time.sleep(0.1)
                    continue
                running = isinstance(exc, Unserved) and any(s == what for s, _ in _alive())
                if running and map_id is not None:
                    raise ApiError(404, "not_found", f"no map {map_id!r}: no running {what} instance serves it") from None
                raise ApiError(503, "unavailable", f"{what} did not answer within {timeout:.1f} s") from None
            except codec.CodecError as exc:
                raise ApiError(502, "bad_gateway", f"{what} sent an unreadable reply: {exc}") from None

    def robot_command(key: str, robot_id: str, command: Any, reply_type: type) -> Any:
        """A robot's command (explore, navigate) to the planning service: the body must name the path's robot."""
        if command.robot_id != robot_id:
            raise ApiError(422, "bad_request", f"command is for {command.robot_id}, path names {robot_id}")
        return call(keys.key(key, robot_id=robot_id), command, reply_type, settings.info_timeout_s, "planning")

    def _alive() -> list[tuple[str, str]]:
        try:
            return bus.alive()
        except Exception:  # noqa: BLE001 - a broken bus means nothing is known alive, not a crash
            log.exception("liveliness query failed")
            return []

    MapIdPath = Annotated[str, PathParam(pattern=MAP_ID, description="map id: lowercase letters, digits, _ . -")]

    # ---------------------------------------------------------------------------------- health
    @app.get("/healthz", response_model=Health, tags=["health"])
    def healthz() -> Health:
        return Health(status="ok")

    @app.get("/readyz", response_model=Readiness, tags=["health"], responses={503: {"model": Readiness}})
    def readyz() -> Any:
        """Ready when every required service has a live instance that does not say it is unhealthy."""
        live: dict[str, list[str]] = {}
        for svc, inst in _alive():
            live.setdefault(svc, []).append(inst)
        try:
            sick = {f"{h.service}/{h.instance}": scrub(h.reason or "unhealthy") for h in bus.health()
                    if h.state == "unhealthy"}
        except Exception:  # noqa: BLE001 - instances that cannot say are counted by liveliness alone
            log.exception("health query failed")
            sick = {}
        missing = [s for s in settings.required_services if s not in live]
        down = [s for s in settings.required_services if s in live and all(f"{s}/{i}" in sick for i in live[s])]
        body = Readiness(ready=not missing and not down, alive=live, missing=missing, unhealthy=sick)
        return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)

    # ------------------------------------------------------------------------------------ maps
    @app.get("/v1/maps", response_model=MapList, tags=["maps"], dependencies=auth, responses=ERRORS)
    def list_maps() -> MapList:
        return call(keys.key("maps.list"), Empty(), MapList, settings.info_timeout_s, "mapping")

    @app.get("/v1/maps/{map_id}", response_model=MapInfo, tags=["maps"], dependencies=auth, responses=ERRORS)
    def get_map(map_id: MapIdPath) -> MapInfo:
        return call(keys.key("map.info", map_id=map_id), MapRequest(map_id=map_id), MapInfo,
                    settings.info_timeout_s, "mapping", map_id=map_id)

    @app.post("/v1/maps/{map_id}/finalize", response_model=MapInfo, tags=["maps"], dependencies=auth,
              responses=ERRORS)
    def finalize_map(map_id: MapIdPath) -> MapInfo:
        """The robot is done exploring: mapping closes the map; lifting and training follow on their own."""
        return call(keys.key("map.finalize", map_id=map_id), MapRequest(map_id=map_id), MapInfo,
                    settings.ply_timeout_s, "mapping", map_id=map_id)

    @app.get(
        "/v1/maps/{map_id}/gaussians.ply", tags=["maps"], dependencies=auth, response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}, "description": "standard 3DGS binary PLY"},
                   **ERRORS},
    )
    def download_ply(map_id: MapIdPath) -> Response:
        from shared.gaussians import GaussianMap, ply_bytes

        gs: GaussianSet = call(keys.key("map.gaussians", map_id=map_id), MapRequest(map_id=map_id), GaussianSet,
                               settings.ply_timeout_s, "mapping", map_id=map_id)
        gmap = GaussianMap(means=gs.means, quats_wxyz=geometry.quat_xyzw_to_wxyz(gs.quats_xyzw).astype(np.float32),
                           log_scales=gs.log_scales, opacity_logits=gs.opacity_logits, sh_dc=gs.sh_dc)
        return Response(ply_bytes(gmap), media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{map_id}.ply"'})

    @app.get(
        "/v1/maps/{map_id}/images/{kind}.png", tags=["maps"], dependencies=auth, response_class=Response,
        responses={200: {"content": {"image/png": {}}}, **ERRORS},
    )
    def map_image(map_id: MapIdPath, kind: Annotated[str, PathParam(pattern="^(topdown|scores|occupancy)$")]) -> Response:
        img: ImageReply = call(keys.key("map.image", map_id=map_id, kind=kind), ImageRequest(map_id=map_id, kind=kind),
                               ImageReply, settings.info_timeout_s, "localization" if kind == "scores" else "planning")
        return Response(img.png, media_type="image/png")

    # ----------------------------------------------------------------------------------- goals
    @app.post("/v1/maps/{map_id}/goals", response_model=GoalResponse, tags=["goals"], dependencies=auth,
              responses=ERRORS)
    def post_goal(
        map_id: MapIdPath,
        image: Annotated[UploadFile, File(description="goal image, JPEG or PNG")],
        category: Annotated[str | None, Form(max_length=64, description="overrides the detected category")] = None,
        method: Annotated[str, Form(pattern=r"^[a-z0-9_]{1,32}(\+refine)?$",
                                    description="gauscoremap (default), gaussnav, retrieval or an ablation; "
                                                "'+refine' adds the render-and-match refinement")] = "gauscoremap",
        robot_id: Annotated[str, Form(pattern=MAP_ID)] = "robot0",
        robot_x: Annotated[float | None, Form(ge=-1e4, le=1e4, description="robot base x (world, m)")] = None,
        robot_y: Annotated[float | None, Form(ge=-1e4, le=1e4, description="robot base y (world, m)")] = None,
        robot_yaw: Annotated[float | None, Form(ge=-10, le=10, description="robot heading (rad)")] = None,
        hfov_deg: Annotated[float | None, Form(ge=HFOV_RANGE_DEG[0], le=HFOV_RANGE_DEG[1],
                                               description="goal camera horizontal field of view (deg); without "
                                                           "it: the EXIF focal length, else estimated with the pose")] = None,
    ) -> GoalResponse:
        t0 = time.perf_counter()
        rgb, data = _read_image(image, settings, slots)
        hfov_source = "caller" if hfov_deg is not None else None
        if hfov_deg is None:  # the photo's EXIF focal length, else the localizer estimates it with the pose
            ex = exif_hfov_deg(data, rgb.shape[1], rgb.shape[0])
            # an EXIF focal length outside the sane range (a fisheye, a corrupt tag) counts as none
            ok = ex is not None and HFOV_RANGE_DEG[0] <= ex.hfov_deg <= HFOV_RANGE_DEG[1]
            hfov_deg, hfov_source = (ex.hfov_deg, "exif") if ok else (None, None)
        t_dec = time.perf_counter()
        robot_pose = None
        if (robot_x is None) != (robot_y is None):
            raise ApiError(422, "bad_request", "robot_x and robot_y come together")
        if robot_x is not None:
            robot_pose = Pose(position=[robot_x, robot_y, 0.0],
                              orientation=geometry.quat_xyzw_from_yaw(robot_yaw or 0.0).tolist())
        else:
            state = bus.robot_state(robot_id)
            robot_pose = state.world_from_base if state is not None else None
        request_id = uuid.uuid4().hex[:16]
        goal = GoalQuery(request_id=request_id, map_id=map_id, image=rgb, category=category or None,
                         robot_pose=robot_pose, method=method, hfov_deg=hfov_deg, hfov_source=hfov_source)
        est: TargetEstimate = call(keys.key("map.localize", map_id=map_id), goal, TargetEstimate,
                                   settings.localize_timeout_s, "localization", idempotent=True)
        t_loc = time.perf_counter()
        path = path_error = None
        if robot_pose is None:
            path_error = ErrorBody(code="no_robot_pose", reason=f"no pose given and none known for {robot_id}")
        else:
            region = next((c for c in est.candidates if c.region_id == est.region_id), None)
            try:
                path = call(keys.key("map.plan", map_id=map_id),
                            PlanRequest(request_id=request_id, map_id=map_id, start=robot_pose.position[:2],
                                        goal=est.target_position, goal_is_object=True,
                                        target_extent=region.extent if region is not None else None),
                            PlannedPath, settings.plan_timeout_s, "planning")
            except ApiError as exc:
                path_error = ErrorBody(code=exc.code, reason=exc.reason)
        t_end = time.perf_counter()
        timings = {"decode_ms": (t_dec - t0) * 1e3, "localize_ms": (t_loc - t_dec) * 1e3,
                   "plan_ms": (t_end - t_loc) * 1e3, "total_ms": (t_end - t0) * 1e3}
        return GoalResponse(estimate=est, path=path, path_error=path_error, timings_ms=timings)

    # ----------------------------------------------------------------------------------- robots
    @app.get("/v1/robots/{robot_id}/state", response_model=RobotState, tags=["robots"], dependencies=auth,
             responses=ERRORS)
    def robot_state(robot_id: Annotated[str, PathParam(pattern=MAP_ID)]) -> RobotState:
        s = bus.robot_state(robot_id)
        if s is None:
            raise ApiError(404, "not_found", f"no state received from robot {robot_id}")
        return s

    @app.post("/v1/robots/{robot_id}/explore", response_model=ExploreStatus, tags=["robots"], dependencies=auth,
              responses=ERRORS)
    def explore(robot_id: Annotated[str, PathParam(pattern=MAP_ID)], command: ExploreCommand) -> ExploreStatus:
        return robot_command("robot.explore", robot_id, command, ExploreStatus)

    @app.post("/v1/robots/{robot_id}/navigate", response_model=NavigateStatus, tags=["robots"], dependencies=auth,
              responses=ERRORS)
    def navigate(robot_id: Annotated[str, PathParam(pattern=MAP_ID)], command: NavigateCommand) -> NavigateStatus:
        """Drive the robot to a goal (e.g. a goal request's target), cancel, or ask how it goes."""
        return robot_command("robot.navigate", robot_id, command, NavigateStatus)

    return app


def _read_image(upload: UploadFile, settings: GatewaySettings, slots: DecodeSlots) -> tuple[np.ndarray, bytes]:
    """(RGB uint8 HxWx3, the encoded bytes) of an uploaded JPEG/PNG, or an ApiError that says what is wrong
    with it."""
    ctype = (upload.content_type or "").split(";")[0].strip().lower()
    if ctype not in ("image/jpeg", "image/png", "image/jpg"):
        raise ApiError(415, "unsupported_media_type", f"goal image must be image/jpeg or image/png, got {ctype or 'none'}")
    data = upload.file.read(settings.max_image_bytes + 1)
    if len(data) > settings.max_image_bytes:
        raise ApiError(413, "too_large", f"goal image exceeds {settings.max_image_bytes} bytes")
    try:
        return decode_goal_image(data, settings.max_image_pixels, slots), data
    except UploadError as exc:
        raise ApiError(exc.status, exc.code, exc.reason) from None


_ABS_PATH = re.compile(r"(?<![\w.:/~-])/(?:[^\s/'\"]+/)+[^\s/'\",;)]*")


def _path_scrubber(data_dir: Path):
    """``reason -> reason`` without the server's filesystem paths: the data directory becomes
    ``<data_dir>``, any other absolute path ``<path>`` (services name files in their errors)."""
    roots = sorted({str(data_dir), str(data_dir.expanduser().resolve())} - {"/", "."}, key=len, reverse=True)

    def scrub(reason: str) -> str:
        for r in roots:
            reason = reason.replace(r, "<data_dir>")
        return _ABS_PATH.sub("<path>", reason)

    return scrub


def schema_files() -> dict[str, object]:
    """``api_schemas/openapi.json`` (for ``gsm schemas``); built with a placeholder key, no bus."""
    app = create_app(GatewaySettings(api_keys=["schema-generation"]), _NoBus(), Path("/nonexistent"))
    return {"openapi.json": app.openapi()}


class _NoBus:
    def query(self, *a: Any, **k: Any) -> Any:
        raise ServiceTimeout("no bus")

    def alive(self) -> list[tuple[str, str]]:
        return []

    def health(self) -> list:
        return []

    def robot_state(self, robot_id: str) -> None:
        return None
