"""``sensor_msgs/Image`` and ``sensor_msgs/CameraInfo`` <-> numpy, and the nr_reloc Frame of a
synchronized colour / depth / camera_info set (no cv_bridge).

Images: ``sensor_msgs/Image`` <-> numpy for the colour encodings rgb8, bgr8, rgba8, bgra8, mono8
(always returned as (H, W, 3) uint8 RGB) and the depth encodings 16UC1 (millimetres, 0 =
invalid) and 32FC1 (metres; NaN / Inf / <= 0 = invalid as in REP 118), always returned as
(H, W) float32 metres with 0 = invalid. Row padding (``step`` > width * bytes per pixel) and
``is_bigendian`` are honoured.

Everything a sensor stream can get wrong raises :class:`FrameRejected`, whose ``reason`` is one
of the stable identifiers in :data:`REJECT_REASONS` (the node counts rejections per reason).
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from nr_reloc.camera import Intrinsics
from nr_reloc.distortion import LensDistortion, Undistorter, UndistorterCache, UnsupportedDistortion, lens_from_camera_info
from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.rosmsg.stamps import stamp_to_seconds

UNSUPPORTED_ENCODING = "unsupported_encoding"
SIZE_MISMATCH = "size_mismatch"
MISSING_CAMERA_INFO = "missing_camera_info"
BAD_CAMERA_INFO = "bad_camera_info"
DEPTH_NAN = "depth_nan"
DEPTH_ALL_INVALID = "depth_all_invalid"
TOO_LARGE = "too_large"
TOO_SMALL = "too_small"
UNSUPPORTED_DISTORTION = "unsupported_distortion"

REJECT_REASONS = (UNSUPPORTED_ENCODING, SIZE_MISMATCH, MISSING_CAMERA_INFO, BAD_CAMERA_INFO, DEPTH_NAN, DEPTH_ALL_INVALID,
                  TOO_LARGE, TOO_SMALL, UNSUPPORTED_DISTORTION)
"""Every reason a frame can be rejected for, in the order the status message lists them."""

COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")

# encoding -> (channels, little-endian dtype of one channel)
_LAYOUT = {
    "rgb8": (3, np.dtype("u1")),
    "bgr8": (3, np.dtype("u1")),
    "rgba8": (4, np.dtype("u1")),
    "bgra8": (4, np.dtype("u1")),
    "mono8": (1, np.dtype("u1")),
    "16UC1": (1, np.dtype("<u2")),
    "32FC1": (1, np.dtype("<f4")),
}
# Channel order that turns each colour encoding into RGB.
_TO_RGB = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2], "bgra8": [2, 1, 0], "mono8": [0, 0, 0]}


class FrameRejected(NrRelocError, ValueError):
    """A sensor frame that cannot be relocalized.

    Attributes:
        reason: one of :data:`REJECT_REASONS` (stable, for counters).
        detail: human-readable explanation naming the offending value.
    """

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


# ---------------------------------------------------------------------------------------------
# images

def image_view(msg: Image) -> np.ndarray:
    """The values of an Image of a supported encoding, without copying them where possible.

    Returns:
        (H, W, C) uint8 for colour encodings (C = 3, 4 or 1 for mono8), (H, W) uint16 for
        16UC1, (H, W) float32 for 32FC1, in the message's byte order: a view on ``msg.data``
        (strided when rows are padded); only a buffer that numpy cannot view (a Python list)
        is copied. The view shares (and keeps alive) the message's buffer.
    Raises:
        FrameRejected: unsupported encoding, or a size / step / buffer length that does not fit.
    """
    enc = msg.encoding
    if enc not in _LAYOUT:
        raise FrameRejected(UNSUPPORTED_ENCODING, f"image encoding {enc!r} is not one of {', '.join(_LAYOUT)}")
    channels, dtype = _LAYOUT[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    if h <= 0 or w <= 0:
        raise FrameRejected(SIZE_MISMATCH, f"{enc} image has size {w}x{h}")
    if step < row_bytes:
        raise FrameRejected(SIZE_MISMATCH, f"{enc} image of width {w} needs step >= {row_bytes}, got {step}")
    data = msg.data
    try:
        buf = np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a list of ints (messages built by hand)
        buf = np.asarray(data, dtype=np.uint8)
    if buf.size != step * h:
        raise FrameRejected(SIZE_MISMATCH, f"{enc} image {w}x{h} with step {step} needs {step * h} bytes, got {buf.size}")
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    # Rows of `step` bytes, the first row_bytes of each holding w * channels values: a strided
    # view (padding skipped), no copy.
    arr = buf.reshape(h, step)[:, :row_bytes].view(dtype).reshape(h, w, channels)
    if channels == 1 and enc in DEPTH_ENCODINGS:
        arr = arr[:, :, 0]
    return arr


def image_to_array(msg: Image) -> np.ndarray:
    """Decode an Image of a supported encoding without changing its values.

    Returns:
        (H, W, C) uint8 for colour encodings (C = 3, 4 or 1 for mono8), (H, W) uint16 for
        16UC1, (H, W) float32 for 32FC1; native byte order, C-contiguous, a copy of the data.
    Raises:
        FrameRejected: unsupported encoding, or a size / step / buffer length that does not fit.
    """
    arr = image_view(msg)
    return np.array(arr, dtype=arr.dtype.newbyteorder("="), order="C")


def color_from_image(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an rgb8 / bgr8 / rgba8 / bgra8 / mono8 Image (alpha dropped).

    C-contiguous; one pass over the pixels, none for an unpadded rgb8 image (whose array then
    shares the message's buffer).
    """
    if msg.encoding not in COLOR_ENCODINGS:
        raise FrameRejected(UNSUPPORTED_ENCODING, f"colour encoding {msg.encoding!r} is not one of {', '.join(COLOR_ENCODINGS)}")
    return _rgb_of_view(image_view(msg), msg.encoding)


def _rgb_of_view(arr: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "mono8":
        out = np.empty(arr.shape[:2] + (3,), np.uint8)
        out[...] = arr  # broadcast the one channel
        return out
    # Basic slices (no fancy indexing): a view, copied once into C order where it is not one already.
    rgb = arr[:, :, 2::-1] if encoding in ("bgr8", "bgra8") else arr[:, :, :3]
    return np.ascontiguousarray(rgb)


def _depth_valid_count(raw: np.ndarray, encoding: str) -> int:
    """Pixels holding a valid depth (finite and > 0) of a 16UC1 / 32FC1 view; raises ``depth_nan``."""
    if encoding == "16UC1":
        return int(np.count_nonzero(raw))
    valid = raw > 0  # False for NaN; +Inf is > 0 and is left out below
    n_inf = int(np.count_nonzero(np.isposinf(raw)))
    n_valid = int(np.count_nonzero(valid)) - n_inf
    if n_valid == 0 and not np.isfinite(raw).any():
        raise FrameRejected(DEPTH_NAN, f"32FC1 depth {raw.shape[1]}x{raw.shape[0]} holds no finite value (all NaN/Inf)")
    return n_valid


def _check_depth_valid(n_valid: int, size: int, min_valid_fraction: float) -> None:
    if n_valid == 0 or n_valid < min_valid_fraction * size:
        raise FrameRejected(
            DEPTH_ALL_INVALID,
            f"depth has {n_valid} valid pixels of {size} ({100.0 * n_valid / size:.2f}%, "
            f"minimum {100.0 * min_valid_fraction:.2f}%)",
        )


def _metres_of_view(raw: np.ndarray, encoding: str) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid, C-contiguous, of a 16UC1 / 32FC1 view."""
    if encoding == "16UC1":
        # Divide, as nr_reloc.datasets.imageio.depth_to_metres and the bag reader do: multiplying by
        # float32(0.001) differs in the last bit for most values, and the seeded solver then gives
        # another pose for a frame received here than for the same frame read from a file or bag.
        # One pass: the uint16 values are cast to float32 and divided in float32 (bit-identical to
        # raw.astype(np.float32) / np.float32(1000.0)).
        return np.divide(raw, np.float32(1000.0), dtype=np.float32)
    depth = np.array(raw, dtype=np.float32, order="C")  # native order, one copy
    depth[~(depth > 0) | np.isposinf(depth)] = 0.0  # NaN, -Inf, <= 0 and +Inf are invalid (REP 118)
    return depth


def depth_from_image(msg: Image, min_valid_fraction: float = 0.0) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid, from a 16UC1 (mm) or 32FC1 (m) Image.

    Args:
        min_valid_fraction: reject the frame when fewer than this fraction of its pixels hold a
            valid depth (finite and > 0); 0 only rejects a frame with no valid pixel at all.
    Raises:
        FrameRejected: ``unsupported_encoding``, ``size_mismatch``, ``depth_nan`` (a 32FC1 image
            without a single finite value) or ``depth_all_invalid`` (too few valid pixels).
    """
    if msg.encoding not in DEPTH_ENCODINGS:
        raise FrameRejected(UNSUPPORTED_ENCODING, f"depth encoding {msg.encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)}")
    raw = image_view(msg)
    _check_depth_valid(_depth_valid_count(raw, msg.encoding), raw.size, min_valid_fraction)
    return _metres_of_view(raw, msg.encoding)


def array_to_image(
    arr: np.ndarray,
    encoding: str,
    stamp: Time | None = None,
    frame_id: str = "",
    row_padding: int = 0,
    bigendian: bool = False,
) -> Image:
    """Encode raw values as an Image (the inverse of :func:`image_to_array`).

    Args:
        arr: (H, W) or (H, W, C) values already in the encoding's channel order and unit.
        row_padding: extra bytes at the end of every row (step = row bytes + padding).
        bigendian: store multi-byte values big-endian and set ``is_bigendian``.
    """
    if encoding not in _LAYOUT:
        raise ValueError(f"cannot encode {encoding!r}; supported: {', '.join(_LAYOUT)}")
    channels, dtype = _LAYOUT[encoding]
    a = np.asarray(arr)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] != channels:
        raise ValueError(f"{encoding} needs (H, W, {channels}) values, got shape {np.asarray(arr).shape}")
    h, w = a.shape[:2]
    a = a.astype(dtype.newbyteorder(">" if bigendian and dtype.itemsize > 1 else "<"), copy=False)
    rows = np.ascontiguousarray(a).view(np.uint8).reshape(h, w * channels * dtype.itemsize)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((h, int(row_padding)), np.uint8)], axis=1)
    msg = Image()
    msg.header = Header(stamp=stamp if stamp is not None else Time(), frame_id=frame_id)
    msg.height, msg.width = h, w
    msg.encoding = encoding
    msg.is_bigendian = bool(bigendian)
    msg.step = rows.shape[1]
    msg.data = rows.tobytes()
    return msg


def color_to_image(rgb: np.ndarray, encoding: str = "rgb8", **kw) -> Image:
    """Image from (H, W, 3) uint8 RGB in any colour encoding (mono8 = rounded mean; alpha 255)."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    if encoding == "mono8":
        vals = np.round(rgb.astype(np.float32).mean(axis=2)).astype(np.uint8)
    else:
        vals = rgb[:, :, [2, 1, 0]] if encoding.startswith("bgr") else rgb
        if encoding.endswith("a8"):
            vals = np.concatenate([vals, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return array_to_image(vals, encoding, **kw)


def depth_to_image(depth_m: np.ndarray, encoding: str = "16UC1", **kw) -> Image:
    """Image from (H, W) metres with 0 = invalid: 16UC1 rounds to mm (clipped to 65535),
    32FC1 writes invalid pixels as NaN (REP 118)."""
    d = np.asarray(depth_m, dtype=np.float32)
    if encoding == "16UC1":
        vals = np.clip(np.round(np.nan_to_num(d, nan=0.0, posinf=0.0) * 1000.0), 0, 65535).astype(np.uint16)
    elif encoding == "32FC1":
        vals = np.where(d > 0, d, np.float32(np.nan)).astype(np.float32)
    else:
        raise ValueError(f"depth encoding must be 16UC1 or 32FC1, got {encoding!r}")
    return array_to_image(vals, encoding, **kw)


# ---------------------------------------------------------------------------------------------
# camera info and frames

def intrinsics_from_camera_info(msg: CameraInfo | None) -> Intrinsics:
    """Pinhole intrinsics from ``CameraInfo.k`` (fx = k[0], fy = k[4], cx = k[2], cy = k[5]).

    Depth is expected registered to colour; the lens distortion is read by
    :func:`distortion_from_camera_info`.
    Raises:
        FrameRejected: ``missing_camera_info`` for None, ``bad_camera_info`` for a zero /
            non-finite focal length or a zero image size.
    """
    if msg is None:
        raise FrameRejected(MISSING_CAMERA_INFO, "no sensor_msgs/CameraInfo received yet")
    k = np.asarray(msg.k, dtype=np.float64)
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise FrameRejected(BAD_CAMERA_INFO, f"camera_info K has fx={fx}, fy={fy}, cx={cx}, cy={cy}; focal lengths must be finite and > 0")
    if msg.width <= 0 or msg.height <= 0:
        raise FrameRejected(BAD_CAMERA_INFO, f"camera_info image size is {msg.width}x{msg.height}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(msg.width), int(msg.height))


def distortion_from_camera_info(msg: CameraInfo) -> LensDistortion | None:
    """The lens distortion of ``msg`` (``distortion_model`` and ``d``), None where D is empty or zero.

    Raises:
        FrameRejected: ``unsupported_distortion`` for a model other than plumb_bob / rational_polynomial
            with a non-zero D (``equidistant`` included) or a D that does not fit its model.
    """
    try:
        return lens_from_camera_info(str(msg.distortion_model), [float(v) for v in msg.d])
    except UnsupportedDistortion as e:
        raise FrameRejected(UNSUPPORTED_DISTORTION, str(e)) from None


def camera_info_from_intrinsics(intr: Intrinsics, stamp: Time | None = None, frame_id: str = "",
                                distortion: LensDistortion | None = None) -> CameraInfo:
    """A CameraInfo of the pinhole ``intr`` (K and P) with ``distortion`` as its model and D (None: D = 0)."""
    msg = CameraInfo()
    msg.header = Header(stamp=stamp if stamp is not None else Time(), frame_id=frame_id)
    msg.width, msg.height = int(intr.width), int(intr.height)
    msg.distortion_model = "plumb_bob" if distortion is None else distortion.model
    msg.d = [0.0] * 5 if distortion is None else [float(v) for v in distortion.coefficients]
    msg.k = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def check_image_size(msg: Image, max_pixels: int | None = None, min_side: int = 1) -> None:
    """Refuse an image by its header alone, before its buffer is decoded.

    Raises:
        FrameRejected: ``too_large`` when width x height exceeds ``max_pixels`` (None = no limit),
            ``too_small`` when the width or height is below ``min_side`` pixels.
    """
    w, h = int(msg.width), int(msg.height)
    if max_pixels is not None and w * h > max_pixels:
        raise FrameRejected(TOO_LARGE, f"image is {w}x{h} = {w * h} pixels, more than max_pixels {max_pixels}")
    if w < min_side or h < min_side:
        raise FrameRejected(TOO_SMALL, f"image is {w}x{h}, smaller than min_image_side {min_side} pixels")


def check_messages(
    color: Image, depth: Image, info: CameraInfo | None, min_valid_depth_fraction: float = 0.0,
    max_pixels: int | None = None, min_side: int = 1,
) -> tuple[Intrinsics, LensDistortion | None]:
    """Every check of :func:`frame_from_messages`, on views of the buffers (nothing is copied).

    The node runs this when a synchronized set arrives, so that every bad frame is counted,
    and builds the Frame (:func:`frame_from_checked`) only for the frames it solves.
    Returns the camera intrinsics and lens distortion (None: pinhole images); raises
    :class:`FrameRejected` for anything that does not fit.
    """
    check_image_size(color, max_pixels, min_side)
    check_image_size(depth, max_pixels, min_side)
    intr = intrinsics_from_camera_info(info)
    lens = distortion_from_camera_info(info)
    if color.encoding not in COLOR_ENCODINGS:
        raise FrameRejected(UNSUPPORTED_ENCODING, f"colour encoding {color.encoding!r} is not one of {', '.join(COLOR_ENCODINGS)}")
    c = image_view(color)
    if depth.encoding not in DEPTH_ENCODINGS:
        raise FrameRejected(UNSUPPORTED_ENCODING, f"depth encoding {depth.encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)}")
    d = image_view(depth)
    _check_depth_valid(_depth_valid_count(d, depth.encoding), d.size, min_valid_depth_fraction)
    if c.shape[:2] != d.shape:
        raise FrameRejected(SIZE_MISMATCH, f"colour is {c.shape[1]}x{c.shape[0]} but depth is {d.shape[1]}x{d.shape[0]} (depth must be registered to colour)")
    if (intr.height, intr.width) != d.shape:
        raise FrameRejected(SIZE_MISMATCH, f"camera_info says {intr.width}x{intr.height} but the images are {d.shape[1]}x{d.shape[0]}")
    return intr, lens


def frame_from_checked(color: Image, depth: Image, intr: Intrinsics, lens: LensDistortion | None = None,
                       undistorters: UndistorterCache | None = None) -> Frame:
    """The Frame of a set that passed :func:`check_messages`: one pass over each image, and a remap
    of each when the camera has a lens distortion (``lens``; its tables come from ``undistorters``,
    built once per camera, or are built for this frame alone)."""
    st = color.header.stamp
    rgb = _rgb_of_view(image_view(color), color.encoding)
    metres = _metres_of_view(image_view(depth), depth.encoding)
    if lens is not None:
        u = undistorters.get(intr, lens) if undistorters is not None else Undistorter(intr, lens)
        rgb, metres = u.undistort_color(rgb), u.undistort_depth(metres)
    return Frame(
        color=rgb,
        depth=metres,
        intrinsics=intr,
        T_world_cam=None,
        frame_id=f"{color.header.frame_id}@{st.sec}.{st.nanosec:09d}",
        timestamp=stamp_to_seconds(st),
        undistorted_from=lens,
    )


def frame_from_messages(
    color: Image, depth: Image, info: CameraInfo | None, min_valid_depth_fraction: float = 0.0,
    max_pixels: int | None = None, min_side: int = 1,
) -> Frame:
    """One nr_reloc Frame (no ground truth) from synchronized colour, depth and camera_info.

    ``frame_id`` is ``"<header.frame_id>@<sec>.<nanosec>"`` of the colour image and ``timestamp``
    its stamp in seconds. Both images are first checked against ``max_pixels`` / ``min_side``
    (see :func:`check_image_size`). Raises :class:`FrameRejected` for anything that does not fit
    (:func:`check_messages`).
    """
    intr, lens = check_messages(color, depth, info, min_valid_depth_fraction, max_pixels, min_side)
    return frame_from_checked(color, depth, intr, lens)
