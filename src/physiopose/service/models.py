"""Pydantic models of every message and body the service accepts or sends (they generate the OpenAPI schema).

Input validation is strict: numbers must be JSON numbers (no strings, no booleans, no NaN/Infinity, no null
inside a landmark), lists have exact lengths, values lie in physical ranges, and unknown keys are rejected.

Output is checked too: the REST handlers return the models below that derive from :class:`ResponseBody`, which
refuses NaN and infinities anywhere in them (JSON has no such numbers), so a handler that computed one answers a
logged 500 (:func:`physiopose.service.app.create_app`'s handler of invalid responses), never invalid JSON or a
silent null.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.skeleton import BONE_TYPES, FIXED_BONES, INITIAL_RATIOS

N = 33
PARTICIPANT_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:@-]{0,127}$"

ParticipantId = Annotated[
    str,
    Field(
        pattern=PARTICIPANT_ID_PATTERN,
        description=(
            "The client's name for the person (1-128 characters: letters, digits and . _ : @ -). It is scoped to the "
            "tenant: another tenant's participant with the same id is a different person."
        ),
        examples=["p01"],
    ),
]
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
NormCoord = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-10.0, le=10.0)]
WorldCoord = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-5.0, le=5.0)]
Visibility = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=1.0)]
NormPoint = Annotated[list[NormCoord], Field(min_length=2, max_length=3)]
WorldPoint = Annotated[list[WorldCoord], Field(min_length=3, max_length=3)]
Point = Annotated[list[float | None], Field(min_length=3, max_length=3)]

MAX_SEQ = 2**53
"""Largest ``seq`` of a frame (exact as a JSON number everywhere); a larger one is rejected and not echoed."""
MAX_UPDATES = 2**53 - 1
"""Largest measurement count a state may carry: exact as a JSON number everywhere, and far from int64's wrap
(2**63), so the engine's counters cannot overflow (2**53 frames at 60 frames/s take 4.7 million years)."""


MIN_FOV_DEG, MAX_FOV_DEG = 1.0, 179.0
"""Fields of view a camera may have (``hfov_deg``, and what ``fx``/``fy`` give across the image's width/height)."""
FOCAL_PER_PIXEL_MIN = 0.5 / math.tan(math.radians(MAX_FOV_DEG) / 2)
"""Smallest focal length per pixel of image size (0.0044: a 179° field of view)."""
FOCAL_PER_PIXEL_MAX = 0.5 / math.tan(math.radians(MIN_FOV_DEG) / 2)
"""Largest focal length per pixel of image size (57.3: a 1° field of view)."""


class CameraSpec(BaseModel):
    """The camera of the stream: intrinsics in pixels, or the image size and (optionally) its field of view.

    Give ``width`` and ``height`` always; then either all of ``fx, fy, cx, cy`` (pixels), or ``hfov_deg`` (field of
    view across the width; square pixels, centred principal point), or neither (65° across the longer side).
    """

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"width": 1280, "height": 720, "fx": 1108.5, "fy": 1108.5, "cx": 640.0, "cy": 360.0},
                {"width": 1920, "height": 1080, "hfov_deg": 66.0},
            ]
        },
    )
    width: Annotated[int, Field(strict=True, ge=16, le=20000)]
    height: Annotated[int, Field(strict=True, ge=16, le=20000)]
    fx: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)] | None = None
    fy: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)] | None = None
    cx: Finite | None = None
    cy: Finite | None = None
    hfov_deg: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=MIN_FOV_DEG, lt=MAX_FOV_DEG)] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> CameraSpec:
        k = [self.fx, self.fy, self.cx, self.cy]
        if any(v is not None for v in k) and not all(v is not None for v in k):
            raise ValueError("give all of fx, fy, cx, cy (pixels) or none of them")
        if self.fx is not None and self.hfov_deg is not None:
            raise ValueError("give either the intrinsics fx, fy, cx, cy or hfov_deg, not both")
        if self.fx is not None:
            self._check_intrinsics()
        return self

    def _check_intrinsics(self) -> None:
        """Intrinsics a real camera can have: the field of view each focal length gives across its image side lies
        in ``hfov_deg``'s range (1°-179°), and the principal point within one image size of the image.

        Every number is finite and positive already; these bounds keep the engine's lines of sight computable
        (``fx = 1e-300`` or ``cx = 1e308`` made it divide by zero: a 500 / 1011 before issue 22)."""
        assert self.fx is not None and self.fy is not None and self.cx is not None and self.cy is not None
        for name, f, size in (("fx", self.fx, self.width), ("fy", self.fy, self.height)):
            lo, hi = size * FOCAL_PER_PIXEL_MIN, size * FOCAL_PER_PIXEL_MAX
            if not lo <= f <= hi:
                raise ValueError(
                    f"{name}={f:.6g} px is no focal length for {size} px (a field of view of "
                    f"{MIN_FOV_DEG:g}°-{MAX_FOV_DEG:g}° needs {lo:.4g}-{hi:.4g} px)"
                )
        for name, c, size in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            if not -size <= c <= 2 * size:
                raise ValueError(f"{name}={c:.6g} px lies more than an image size ({size} px) outside the image")

    def to_camera(self):  # -> physiopose.Camera
        from physiopose.engine.camera import Camera

        if self.fx is not None:
            return Camera(float(self.fx), float(self.fy), float(self.cx), float(self.cy), self.width, self.height)
        return Camera.from_fov(self.width, self.height, self.hfov_deg)


class ResponseBody(BaseModel):
    """A REST response body: every float in it (nested lists and mappings included) must be finite.

    (``allow_inf_nan`` is a model's own setting: a model nested in a response derives from this class too.)"""

    model_config = ConfigDict(allow_inf_nan=False)


class CameraOut(ResponseBody):
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


# the values of a bone-ratio state's three mappings (bone type -> value)
_Ratio = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, lt=1)]
_Std = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=1e-9, lt=1)]

RATIO_BAND = (0.5, 2.0)
"""A bone's ratio must lie within these factors of the paper's initial ratio
(``physiopose.engine.skeleton.INITIAL_RATIOS``):
the engine rejects measurements more than 15 % away from it, so its own estimates stay well inside; ratios all
``1e-300`` used to be accepted and streams then reported ratios of 0."""
FIXED_SUM_TOLERANCE = 0.01
"""The fixed bones' ratios (pelvis + both sides' ulna, humerus, femur and tibia) sum to 1 (the engine renormalises
them after every update); a given state may be off by this much (values rounded to a few digits)."""
_Updates = Annotated[int, Field(strict=True, ge=0, le=MAX_UPDATES)]


class BoneRatios(BaseModel):
    """A participant's bone-ratio Kalman state, exactly ``physiopose.BoneRatioState.to_dict()``.

    Keys of each mapping: ``ulna, humerus, femur, tibia, pelvis, shoulder_width, spine, lateral_trunk``.
    """

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "ratios": {
                        "ulna": 0.0871,
                        "humerus": 0.1003,
                        "femur": 0.1478,
                        "tibia": 0.1281,
                        "pelvis": 0.0734,
                        "shoulder_width": 0.1244,
                        "spine": 0.1873,
                        "lateral_trunk": 0.1869,
                    },
                    "std": {
                        "ulna": 0.0011,
                        "humerus": 0.0012,
                        "femur": 0.0016,
                        "tibia": 0.0015,
                        "pelvis": 0.0010,
                        "shoulder_width": 0.0017,
                        "spine": 0.0024,
                        "lateral_trunk": 0.0025,
                    },
                    "n_updates": {t: 288 for t in BONE_TYPES},
                }
            ]
        },
    )
    ratios: Annotated[dict[str, _Ratio], Field(description="bone type -> length / summed fixed bone length")]
    std: Annotated[dict[str, _Std], Field(description="bone type -> Kalman standard deviation of the ratio")]
    n_updates: Annotated[dict[str, _Updates], Field(description="bone type -> accepted measurements")] = {}

    @model_validator(mode="after")
    def _types(self) -> BoneRatios:
        for part in ("ratios", "std"):
            keys = set(getattr(self, part))
            if keys != set(BONE_TYPES):
                raise ValueError(
                    f"{part} must have exactly the bone types {', '.join(BONE_TYPES)}; "
                    f"missing {sorted(set(BONE_TYPES) - keys) or 'none'}, "
                    f"unknown {sorted(keys - set(BONE_TYPES)) or 'none'}"
                )
        unknown = set(self.n_updates) - set(BONE_TYPES)
        if unknown:
            raise ValueError(f"n_updates has unknown bone types {sorted(unknown)}")
        lo, hi = RATIO_BAND
        for t in BONE_TYPES:
            r, r0 = self.ratios[t], INITIAL_RATIOS[t]
            if not lo * r0 <= r <= hi * r0:
                raise ValueError(
                    f"ratios.{t}={r:.6g} is not a human proportion (allowed {lo * r0:.4g}-{hi * r0:.4g}, "
                    f"{lo:g}-{hi:g} times the initial {r0:g})"
                )
        total = sum(self.ratios[t] for t, _side, _a, _b in FIXED_BONES)  # one row per side
        if abs(total - 1.0) > FIXED_SUM_TOLERANCE:
            raise ValueError(
                f"the fixed bones' ratios (pelvis + both sides' ulna, humerus, femur, tibia) sum to {total:.6g}, "
                f"not 1 (± {FIXED_SUM_TOLERANCE:g})"
            )
        return self

    def to_state(self):  # -> physiopose.BoneRatioState
        from physiopose.engine.bones import BoneRatioState

        return BoneRatioState.from_dict(self.model_dump())


# --- WebSocket messages, client -> server ---------------------------------------------------------------------
class StartMessage(BaseModel):
    """First message of a stream: opens a refinement session."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "type": "start",
                    "participant_id": "p01",
                    "fps": 30.0,
                    "camera": {"width": 1280, "height": 720, "hfov_deg": 60.0},
                    "height_m": 1.75,
                }
            ]
        },
    )
    type: Literal["start"]
    participant_id: ParticipantId | None = Field(
        None,
        description=(
            "Whose bone ratios to start from and to store (every store_every frames and at the end). None: an "
            "anonymous session that starts from the paper's initial ratios and stores nothing."
        ),
    )
    fps: Annotated[
        float,
        Field(
            strict=True,
            allow_inf_nan=False,
            gt=0,
            description=("Frame rate of the stream (frames/s); the filter needs more than 20."),
        ),
    ]
    camera: CameraSpec | None = Field(
        None,
        description=(
            "The camera; None estimates the image aspect ratio from the first frame and assumes a 65° field of view."
        ),
    )
    height_m: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.5, le=2.8)] | None = Field(
        None, description="The person's height in metres (metric output); None keeps BlazePose's scale."
    )
    bone_ratios: BoneRatios | None = Field(
        None, description=("Start from this state instead of the participant's stored one.")
    )
    reset: bool = Field(False, description="Ignore the participant's stored state (start from the initial ratios).")
    store: bool = Field(True, description="Store the participant's state during and after the session.")


class FrameMessage(BaseModel):
    """One frame of BlazePose output. ``normalized``, ``world`` and ``visibility`` all null (or absent) = no person."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "type": "frame",
                    "seq": 0,
                    "timestamp_s": 0.0,
                    "normalized": [[0.512, 0.221, -0.31], "... 33 points [x, y] or [x, y, z]"],
                    "world": [[0.021, -0.612, -0.118], "... 33 points [x, y, z]"],
                    "visibility": [0.998, "... 33 values"],
                },
                {
                    "type": "frame",
                    "seq": 1,
                    "timestamp_s": 0.033,
                    "normalized": None,
                    "world": None,
                    "visibility": None,
                },
            ]
        },
    )
    type: Literal["frame"]
    seq: Annotated[int, Field(strict=True, ge=0, le=MAX_SEQ)] | None = Field(
        None, description="Client's frame number, echoed in the result."
    )
    timestamp_s: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)] | None = Field(
        None, description="Time of the frame in seconds; must increase from frame to frame. Echoed."
    )
    normalized: Annotated[list[NormPoint], Field(min_length=N, max_length=N)] | None = Field(
        None, description="33 BlazePose normalized landmarks [x, y(, z)]: fractions of the image width/height."
    )
    world: Annotated[list[WorldPoint], Field(min_length=N, max_length=N)] | None = Field(
        None, description="33 BlazePose world landmarks [x, y, z]: metres, hip-centred, x right, y down, z away."
    )
    visibility: Annotated[list[Visibility], Field(min_length=N, max_length=N)] | None = Field(
        None, description="33 visibilities in [0, 1]."
    )

    @model_validator(mode="after")
    def _all_or_none(self) -> FrameMessage:
        given = [v is not None for v in (self.normalized, self.world, self.visibility)]
        if any(given) and not all(given):
            raise ValueError("give all of normalized, world and visibility, or none of them (no person)")
        return self


class EndMessage(BaseModel):
    """Ends the session: the participant's state is stored and the server answers ``ended`` and closes (1000)."""

    model_config = ConfigDict(extra="forbid")
    type: Literal["end"]


ClientMessage = Annotated[StartMessage | FrameMessage | EndMessage, Field(discriminator="type")]
CLIENT_MESSAGE = TypeAdapter(ClientMessage)


# --- WebSocket messages, server -> client ---------------------------------------------------------------------
class Limits(BaseModel):
    max_message_bytes: int
    max_frame_rate: float
    max_fps: float
    max_streams_per_key: int
    store_every: int
    idle_timeout_s: float


class BinaryOffer(BaseModel):
    """The binary frame format the server accepts beside JSON (``docs/SERVICE.md``, "Binary frames")."""

    version: int = Field(description="Version of the format (the magic numbers end in it).")
    frames_magic: str = Field(description="First 4 bytes of a binary frames message (client -> server).")
    results_magic: str = Field(description="First 4 bytes of a binary results message (server -> client).")
    dtypes: list[str] = Field(description="Float types a frames message may use (its results use the same).")
    max_batch_frames: int = Field(description="Most frames one binary message may carry.")


class StartedMessage(BaseModel):
    type: Literal["started"] = "started"
    session_id: str
    participant_id: str | None
    resumed: bool = Field(description="True if the session starts from the participant's stored state.")
    bone_ratios: BoneRatios
    camera: CameraOut | None
    fps: float
    limits: Limits
    binary: BinaryOffer | None = Field(
        None, description="Offered: the client may send binary batches of frames from now on (None: JSON only)."
    )


class ResultMessage(BaseModel):
    """The refined frame, one per accepted frame message, in order."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "type": "result",
                    "frame": 0,
                    "seq": 0,
                    "timestamp_s": 0.0,
                    "detected": True,
                    "world": [[0.031, -0.634, -0.101], "... 33"],
                    "camera_frame": [[0.131, -0.484, 3.399], "... 33"],
                    "angles": {"left_elbow_flexion": 12.3, "...": 0.0},
                    "bone_ratios": {"ulna": 0.0818, "...": 0.0},
                    "swapped": [False, False],
                    "cost": 0.0123,
                    "iterations": 14,
                    "server_ms": 2.6,
                }
            ]
        }
    )
    type: Literal["result"] = "result"
    frame: int = Field(description="Index of this frame in the session (0, 1, ...).")
    seq: int | None
    timestamp_s: float | None
    detected: bool
    world: list[Point] | None = Field(description="33 refined landmarks, metres, hip-centred; null if no person.")
    camera_frame: list[Point] | None = Field(description="33 refined landmarks, metres, camera frame.")
    angles: dict[str, float | None] = Field(description=f"Body angles in degrees: {', '.join(ANGLE_NAMES)}.")
    bone_ratios: dict[str, float] = Field(description="Current ratio estimates per bone type.")
    swapped: tuple[bool, bool] = Field(description="(upper, lower) body left/right relabelling applied.")
    cost: float | None
    iterations: int
    server_ms: float = Field(description="Time the server spent on this frame, milliseconds.")


class ErrorMessage(BaseModel):
    """A rejected message. The stream continues unless a close frame follows (see ``docs/SERVICE.md``)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "type": "error",
                    "code": "invalid_frame",
                    "seq": 12,
                    "message": "world[5][2]: Input should be a finite number",
                    "fatal": False,
                }
            ]
        }
    )
    type: Literal["error"] = "error"
    code: str
    message: str
    seq: int | None = None
    fatal: bool = Field(False, description="True if the server closes the stream after this message.")


class EndedMessage(BaseModel):
    type: Literal["ended"] = "ended"
    frames: int
    stored: bool
    bone_ratios: BoneRatios


# --- REST -------------------------------------------------------------------------------------------------------
class ParticipantOut(ResponseBody):
    participant_id: str
    bone_ratios: BoneRatios
    frames_total: int = Field(description="Frames refined for this participant, as of the stored state.")
    sessions: int
    created_at: str | None
    updated_at: str | None


class ParticipantPut(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bone_ratios: BoneRatios


class ParticipantList(ResponseBody):
    participants: list[str]


class RefineOptions(BaseModel):
    """Options of ``POST /v1/refine`` (the ``options`` part of a multipart upload, or query parameters)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"fps": 30.0, "camera": {"width": 1920, "height": 1080, "hfov_deg": 66.0}, "participant_id": "p01"}
            ]
        },
    )
    fps: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, le=1000)] | None = Field(
        None, description="Frame rate; default: estimated from the file's times."
    )
    camera: CameraSpec | None = Field(
        None,
        description=("Default: the file's width/height with a 65° field of view if it records them, else estimated."),
    )
    height_m: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.5, le=2.8)] | None = None
    participant_id: ParticipantId | None = None
    bone_ratios: BoneRatios | None = None
    reset: bool = False
    store: bool = True


class RefineResponse(ResponseBody):
    """A refined recording (``physiopose.RefinementResult`` as JSON; NaN is null)."""

    n_frames: int
    fps: float
    camera: CameraOut
    time_s: list[float]
    detected: list[bool]
    world: list[list[Point]] = Field(description="(T, 33, 3) metres, hip-centred")
    camera_frame: list[list[Point]] = Field(description="(T, 33, 3) metres, camera frame")
    angles: dict[str, list[float | None]] = Field(description="name -> (T,) degrees")
    bone_ratios: BoneRatios
    ratio_history: list[list[float]] = Field(description=f"(T, 8) ratios after each frame: {', '.join(BONE_TYPES)}")
    swapped: list[tuple[bool, bool]]
    cost: list[float | None]
    iterations: list[int]
    participant_id: str | None
    stored: bool


class Health(ResponseBody):
    status: Literal["ok", "degraded"]
    version: str
    database: str
    schema_revision: str | None


class RangeOfMotion(ResponseBody):
    min: float = Field(description="Smallest value, degrees.")
    max: float = Field(description="Largest value, degrees.")
    range: float = Field(description="max - min, degrees.")


class SessionSummary(ResponseBody):
    """A finished recorded stream (``GET /v1/sessions/{session_id}``)."""

    session_id: str
    participant_id: str | None
    frames: int = Field(description="Refined frames recorded.")
    frames_detected: int = Field(description="Of them, frames with a person.")
    duration_s: float = Field(description="Time from the first recorded frame to the last.")
    fps: float
    truncated: bool = Field(description="The record stopped before the stream did (see truncated_reason).")
    truncated_reason: str | None = Field(
        description="Why: stream_frames, worker_frames or key_bytes (physiopose.service.records.TRUNCATED_BECAUSE)."
    )
    range_of_motion_deg: dict[str, RangeOfMotion | None] = Field(
        description=f"Each body angle's range over the frames with a person (null: never measured): "
        f"{', '.join(ANGLE_NAMES)}."
    )
    downloads: list[str] = Field(description="Paths of the session's files.")


class StreamSchema(ResponseBody):
    """``GET /v1/stream/schema``: the JSON Schemas of the WebSocket messages."""

    url: str
    client_to_server: dict[str, dict[str, Any]] = Field(description="Message name -> JSON Schema.")
    server_to_client: dict[str, dict[str, Any]] = Field(description="Message name -> JSON Schema.")
    close_codes: dict[str, str] = Field(description="WebSocket close code -> when the server closes with it.")


MAX_DETAIL_CHARS = 300
"""Longest error text the service sends (a REST ``detail``, a WebSocket error ``message``): one line that names
the problem, never a copy of the input."""


def one_line(text: str, limit: int = MAX_DETAIL_CHARS) -> str:
    """``text`` on one line (control characters as spaces) and at most ``limit`` characters."""
    flat = "".join(c if c.isprintable() else " " for c in text)
    return flat if len(flat) <= limit else flat[: limit - 1] + "…"


def _loc_part(p: object) -> str:
    """One step of an error's location; a key from the input is cut short (keys can be as long as a message)."""
    text = str(p)
    return text if len(text) <= 40 else text[:40] + "…"


def format_validation_error(exc: Exception, limit: int = 3) -> str:
    """A short one-line text of a pydantic ValidationError: ``world[5][2]: Input should be a finite number``
    (at most :data:`MAX_DETAIL_CHARS` characters, keys from the input cut short)."""
    errors = getattr(exc, "errors", None)
    if errors is None:
        return one_line(str(exc))
    parts = []
    try:
        items = errors(include_url=False, include_context=False, include_input=False)
    except TypeError:  # FastAPI's RequestValidationError: a plain list (its inputs are never printed here)
        items = errors()
    for e in items[:limit]:
        loc = list(e.get("loc", ()))
        # drop the discriminator tag pydantic puts first for a tagged union ("frame", "start", ...)
        if loc and loc[0] in ("start", "frame", "end"):
            loc = loc[1:]
        text = ""
        for p in loc:
            text += f"[{p}]" if isinstance(p, int) else (f".{_loc_part(p)}" if text else _loc_part(p))
        msg = e.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        parts.append(f"{text}: {msg}" if text else msg)
    more = len(items) - limit
    return one_line("; ".join(parts) + (f" (and {more} more)" if more > 0 else ""))
