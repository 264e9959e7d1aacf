"""The VOT toolkit over TraX (``vot-trax``): serve a tracker's rectangles and per-frame confidence.

``fusion-adapter vot --adapter DIR`` (``vot_cli``) builds the fused tracker and calls :func:`serve`,
which answers the toolkit's TraX requests until it quits:

* ``initialize``: one rectangle (a polygon is reduced to its bounding box) on the first frame; the
  reply is that rectangle with confidence 1;
* ``frame``: the tracker's box as a rectangle and ``confidence`` = its score for the frame (the peak
  of the score map), which long-term and RGB-D analyses threshold;
* ``quit``: the loop ends, exit status 0.

Every channel is read from a file path, a memory image or an encoded buffer. With ``depth`` or ``ir``
beside ``color`` (``channels=("color", "depth")``) each request's frames are stacked as the second-sensor
readers stack them (H x W x (3 + C): RGB, then the depth prepared by ``aux`` (a ``DepthPreprocessing``;
16-bit millimetres in) or the infrared by a ``ThermalPreprocessing`` (8 or 16 bits in), decoded by the same
functions), for a tracker whose side branches read those C aux channels (``tracker.aux_channels``); the two must
agree before the session starts.

A request the tracker cannot answer (an unreadable image, a box without area, several objects) ends the
session with a TraX quit message whose reason says why, so the client gets a TraX error instead of
waiting; a malformed message makes the TraX library report an error, and the
loop ends with :class:`TraxSessionError`.
"""

from __future__ import annotations

import os
import select
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..errors import FusionAdapterError
from ..sensor import check_sensor
from . import require

__all__ = [
    "SERVED_CHANNELS",
    "SUPPORTED_CHANNELS",
    "AUX_CHANNELS",
    "TraxSessionError",
    "check_channels",
    "check_tracker_channels",
    "protect_protocol_stream",
    "serve",
]

#: Channels a TraX client may send; the tracker reads color, plus at most one second sensor.
SUPPORTED_CHANNELS = ("color", "depth", "ir")
#: What :func:`serve` asks for unless told otherwise.
SERVED_CHANNELS = ("color",)
#: The second-sensor channels and the modality their frames carry in a stacked frame.
AUX_CHANNELS = {"depth": "depth", "ir": "thermal"}


class TraxSessionError(FusionAdapterError, RuntimeError):
    """The TraX session ended in an error (a malformed message, a request the tracker cannot answer)."""


class _RequestError(FusionAdapterError):
    """A well-formed request the tracker cannot answer; ends the session with a TraX quit and this reason."""


def check_channels(channels: Sequence[str]) -> tuple[str, ...]:
    """The TraX channels to ask the client for: color, and at most one of depth and ir (one second sensor)."""
    wanted = tuple(dict.fromkeys(c.strip() for c in channels if c.strip()))
    unknown = [c for c in wanted if c not in SUPPORTED_CHANNELS]
    if unknown:
        raise FusionAdapterError(
            f"unknown TraX channel(s) {', '.join(unknown)}; TraX has {', '.join(SUPPORTED_CHANNELS)}"
        )
    if "color" not in wanted:
        raise FusionAdapterError("the tracker needs the color channel; pass --channels color")
    sensors = [c for c in wanted if c in AUX_CHANNELS]
    if len(sensors) > 1:
        raise FusionAdapterError(
            f"the channels {', '.join(sensors)} are two second sensors; a stacked frame carries one: pass "
            "--channels color,depth or --channels color,ir"
        )
    return wanted


def check_tracker_channels(tracker: Any, channels: Sequence[str], aux: Any = None) -> None:
    """Refuse a session whose channels do not give ``tracker`` the aux channels its side branches read."""
    reads = int(getattr(tracker, "aux_channels", 0))
    sensors = [c for c in channels if c in AUX_CHANNELS]
    if reads and not sensors:
        raise FusionAdapterError(
            f"the tracker's side branches read {reads} aux channel(s) of a second sensor; serve it with "
            "--channels color,depth (or color,ir)"
        )
    if sensors and not reads:
        raise FusionAdapterError(
            f"the tracker's side branches read RGB only, so the {sensors[0]} channel would go unused; serve it "
            "with --channels color"
        )
    if sensors and aux is not None and aux.channels != reads:
        raise FusionAdapterError(
            f"the {sensors[0]} frames are prepared as {aux.channels} channel(s) ({aux.form}) but the side branches "
            f"read {reads}; choose the form they were trained on (--depth-form / --infrared-form gray: 1, else 3)"
        )
    expected = getattr(tracker, "sensor", None)
    if sensors and aux is not None and expected is not None:
        served = {"modality": AUX_CHANNELS[sensors[0]], "channels": aux.channels, "preprocessing": aux.to_dict()}
        check_sensor(
            expected, served, f"the TraX session's {sensors[0]} channel",
            "serve the sensor and preparation the adapter was trained on (its adapter.json 'sensor': --channels, "
            "--depth-form / --infrared-form), or pass --allow-sensor-mismatch to serve these frames anyway",
        )  # fmt: skip


def protect_protocol_stream() -> None:
    """Keep stray prints out of the TraX stream: when TraX talks over stdin/stdout, move it to private
    descriptors (TRAX_IN / TRAX_OUT) and point file descriptor 1 at stderr."""
    if any(os.environ.get(v) for v in ("TRAX_SOCKET", "TRAX_IN", "TRAX_OUT")):
        return  # the client chose the channel (a socket, or descriptors of its own)
    sys.stdout.flush()
    protocol_in, protocol_out = os.dup(0), os.dup(1)
    os.environ["TRAX_IN"], os.environ["TRAX_OUT"] = str(protocol_in), str(protocol_out)
    os.dup2(2, 1)


def serve(
    tracker: Any,
    *,
    channels: Sequence[str] = SERVED_CHANNELS,
    aux: Any = None,
    name: str = "fusion-adapter",
    description: str = "",
    metadata: dict[str, str] | None = None,
    log: Callable[[str], None] | None = None,
) -> int:
    """Answer TraX requests with ``tracker`` (``initialize(image, box)`` / ``track(image) -> (box, score)``).

    ``aux`` prepares the depth or ir channel (default ``DepthPreprocessing()`` / ``ThermalPreprocessing()``).
    Returns the number of frames tracked when the client quits; raises :class:`TraxSessionError` when
    the session breaks (after telling the client why, when it still can).
    """
    trax = require("trax", package="vot-trax", extra="vot")
    from trax.server import Server

    from ..data.multimodal import DepthPreprocessing, ThermalPreprocessing

    channels = check_channels(channels)
    sensor = next((c for c in channels if c in AUX_CHANNELS), None)
    if sensor is not None and aux is None:
        aux = DepthPreprocessing() if sensor == "depth" else ThermalPreprocessing()
    check_tracker_channels(tracker, channels, aux)

    def frame(images: dict[str, Any] | None) -> np.ndarray:
        color = _read_color(images)
        return color if sensor is None else _stack(color, _read_aux(images, sensor, aux), sensor)

    say = log or (lambda message: None)
    formats = [trax.Image.PATH, trax.Image.MEMORY, trax.Image.BUFFER]
    try:
        server = Server(
            [trax.Region.RECTANGLE], formats, list(channels), tracker_name=name,
            tracker_description=description, tracker_family="fusion-adapter", metadata=metadata or {},
        )  # fmt: skip
    except trax.TraxException as exc:
        raise TraxSessionError(f"the TraX handshake failed ({exc}); start this command from a TraX client") from None
    frames, initialised = 0, False
    while True:
        try:
            request = server.wait()
        except trax.TraxException as exc:
            if _client_gone():
                raise TraxSessionError(
                    f"the TraX client closed the connection after {frames} frame(s) without sending quit (it exited "
                    "or was killed); nothing is wrong with this tracker"
                ) from None
            _close(server, f"malformed request: {exc}")
            raise TraxSessionError(f"the TraX client sent a request that could not be parsed ({exc})") from None
        try:
            if request.type == trax.TraxStatus.QUIT:
                say(f"quit after {frames} frame(s)")
                _close(server, None)
                return frames
            if request.type == trax.TraxStatus.INITIALIZE:
                box = _initial_box(request.objects)
                tracker.initialize(frame(request.image), box)
                initialised = True
                server.status([(trax.Rectangle.create(*box), {"confidence": 1.0})])
            elif request.type == trax.TraxStatus.FRAME:
                if not initialised:
                    raise _RequestError("a frame arrived before initialize; send initialize first")
                if request.objects:
                    raise _RequestError(
                        "a frame request carried new objects; this tracker follows one object, so re-initialise "
                        "it with an initialize request"
                    )
                output = tracker.track(frame(request.image))
                box, score = output if _is_box_and_score(output) else (output, 1.0)
                x, y, w, h = (float(v) for v in np.asarray(box, dtype=np.float64).reshape(4))
                server.status([(trax.Rectangle.create(x, y, w, h), {"confidence": float(score)})])
                frames += 1
            else:
                raise _RequestError(f"unexpected TraX request {request.type!r}")
        except trax.TraxException as exc:
            raise TraxSessionError(f"the TraX client went away while the tracker answered ({exc})") from None
        except FusionAdapterError as exc:
            reason = str(exc)
            _close(server, reason)
            raise TraxSessionError(f"the TraX session ended: {reason}") from None
        except Exception as exc:  # a fault of the tracker itself: tell the client why, then let it show
            _close(server, f"the tracker failed: {type(exc).__name__}: {exc}")
            raise


def _client_gone() -> bool:
    """Whether the client's end of a stdin/descriptor connection is closed (end of file, nothing left to read);
    unknown (False) for a socket connection."""
    if os.environ.get("TRAX_SOCKET"):
        return False
    descriptor = int(os.environ.get("TRAX_IN", "0"))
    try:
        readable, _, _ = select.select([descriptor], [], [], 0)
        return bool(readable) and os.read(descriptor, 1) == b""
    except (OSError, ValueError):
        return True  # the descriptor itself is gone


def _close(server: Any, reason: str | None) -> None:
    """Send TraX quit (with ``reason`` when the session fails); a client already gone is no further error."""
    import trax

    try:
        server.quit(reason=reason)
    except (trax.TraxException, OSError, AttributeError):
        pass


def _initial_box(objects: Any) -> tuple[float, float, float, float]:
    """The one rectangle an initialize request names (a polygon's bounding box), checked for area."""
    import trax

    if not objects:
        raise _RequestError("initialize carried no object; send the target's rectangle")
    if len(objects) != 1:
        raise _RequestError(f"initialize carried {len(objects)} objects; this tracker follows one object")
    region = objects[0][0] if isinstance(objects[0], tuple) else objects[0]
    kind = _kind(region)
    if kind == trax.Region.RECTANGLE:
        x, y, w, h = (float(v) for v in region.bounds())
    elif kind == trax.Region.POLYGON:
        points = np.asarray([region[i] for i in range(region.size())], dtype=np.float64)
        (x, y), (x2, y2) = points.min(0), points.max(0)
        w, h = x2 - x, y2 - y
    else:
        raise _RequestError(f"initialize carried a {kind} region; this tracker is initialised with a rectangle")
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0):
        raise _RequestError(f"the initial rectangle ({x:g}, {y:g}, {w:g}, {h:g}) has no area; send w > 0 and h > 0")
    return (x, y, w, h)


def _read_color(images: dict[str, Any] | None) -> np.ndarray:
    """The color channel of a request as an HxWx3 RGB uint8 array."""
    import cv2
    import trax

    from ..data.sequence import FrameReadError, read_image

    image = (images or {}).get("color")
    if image is None:
        raise _RequestError("the request has no color image; the tracker reads the color channel")
    kind = _kind(image)
    try:
        if kind == trax.Image.PATH:
            return read_image(image.path())
        if kind == trax.Image.MEMORY:
            array = np.asarray(image.array())
            if array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 1):
                array = np.repeat(array.reshape(array.shape[0], array.shape[1], 1), 3, axis=2)
            if array.dtype != np.uint8:
                raise _RequestError(f"the memory image is {array.dtype}; send 8-bit RGB or gray images")
            return np.ascontiguousarray(array)
        if kind == trax.Image.BUFFER:
            decoded = cv2.imdecode(np.frombuffer(image.buffer(), np.uint8), cv2.IMREAD_COLOR)
            if decoded is None:
                raise _RequestError("the image buffer could not be decoded; send a JPEG or PNG")
            return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)
    except FrameReadError as exc:
        raise _RequestError(str(exc)) from None
    raise _RequestError(f"the color image came as {kind}; send a file path, a memory image or a buffer")


def _read_aux(images: dict[str, Any] | None, channel: str, aux: Any) -> np.ndarray:
    """The ``channel`` image of a request (depth: 16-bit millimetres; ir: 8 or 16 bits) decoded and prepared by
    ``aux``'s own functions, the readers' (a file path or a buffer: ``aux.decode``; then ``aux.prepare``)."""
    from pathlib import Path

    import trax

    from ..data.sequence import FrameReadError

    image = (images or {}).get(channel)
    if image is None:
        raise _RequestError(f"the request has no {channel} image; the tracker reads the color and {channel} channels")
    kind = _kind(image)
    try:
        if kind == trax.Image.PATH:
            return aux.read_file(Path(image.path()), "image")
        if kind == trax.Image.MEMORY:
            return aux.prepare(np.asarray(image.array()), "memory image")
        if kind == trax.Image.BUFFER:
            return aux.prepare(aux.decode(bytes(image.buffer()), "image buffer"), "image buffer")
    except FrameReadError as exc:
        raise _RequestError(str(exc)) from None
    raise _RequestError(f"the {channel} image came as {kind}; send a file path, a memory image or a buffer")


def _stack(color: np.ndarray, sensor_frame: np.ndarray, channel: str) -> np.ndarray:
    """RGB and the prepared second-sensor frame as one H x W x (3 + C) frame, checked for the same size."""
    if sensor_frame.shape[:2] != color.shape[:2]:
        raise _RequestError(
            f"the {channel} image is {sensor_frame.shape[1]}x{sensor_frame.shape[0]} but the color image "
            f"{color.shape[1]}x{color.shape[0]}; send registered frames of one size"
        )
    return np.concatenate([color, sensor_frame], axis=2)


def _kind(item: Any) -> str:
    """A TraX region's or image's type name (a property on regions, a method on images)."""
    kind = item.type
    return kind() if callable(kind) else kind


def _is_box_and_score(output: Any) -> bool:
    return isinstance(output, tuple) and len(output) == 2 and np.ndim(output[1]) == 0
