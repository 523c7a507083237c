"""Camera-frame points <-> ``sensor_msgs/PointCloud2``, and the voxel subsampling of the map cloud.

Points are (N, 3) float32 (metres) with colours (N, 3) uint8 RGB; the message has float32 fields
x, y, z and the usual packed ``rgb`` float32 (bytes 0x00RRGGBB of a little-endian uint32
reinterpreted as float32), 16 bytes per point.
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from nr_reloc.geometry import voxel_keys

_CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
_FIELD_DTYPES = {
    PointField.INT8: "i1", PointField.UINT8: "u1", PointField.INT16: "i2", PointField.UINT16: "u2",
    PointField.INT32: "i4", PointField.UINT32: "u4", PointField.FLOAT32: "f4", PointField.FLOAT64: "f8",
}


def points_to_cloud(points: np.ndarray, colors: np.ndarray, stamp: Time, frame_id: str) -> PointCloud2:
    """PointCloud2 (height 1) of (N, 3) points (float32, metres) and (N, 3) uint8 RGB colours."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    col = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    if len(pts) != len(col):
        raise ValueError(f"{len(pts)} points but {len(col)} colours")
    # One structured array of 16-byte records filled column-wise, then copied once into the message.
    rec = np.empty(len(pts), _CLOUD_DTYPE)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rgb = rec["rgb"]
    np.left_shift(col[:, 0], 16, out=rgb, dtype=np.uint32)
    rgb |= np.left_shift(col[:, 1], 8, dtype=np.uint32)
    rgb |= col[:, 2]
    msg = PointCloud2()
    msg.header = Header(stamp=stamp, frame_id=frame_id)
    msg.height, msg.width = 1, len(pts)
    msg.fields = [
        PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
        PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1),
        PointField(name="z", offset=8, datatype=PointField.FLOAT32, count=1),
        # rgb is declared FLOAT32 by convention (PCL / RViz); its bits are the packed uint32.
        PointField(name="rgb", offset=12, datatype=PointField.FLOAT32, count=1),
    ]
    msg.is_bigendian = False
    msg.point_step = _CLOUD_DTYPE.itemsize
    msg.row_step = msg.point_step * len(pts)
    msg.is_dense = bool(np.isfinite(pts).all())
    data = array.array("B")
    data.frombytes(memoryview(rec).cast("B"))  # one copy; an array.array is taken as is by the message
    msg.data = data
    return msg


def voxel_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point (the first) per cube of edge ``voxel`` metres of (N, 3) ``points``,
    in input order; keeps each kept point's own colour (a mean would blend them)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) == 0 or voxel <= 0:
        return np.arange(len(pts))
    _, first = np.unique(voxel_keys(pts, voxel), return_index=True)
    return np.sort(first)


def cloud_to_points(msg: PointCloud2) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float32, colours (N, 3) uint8 RGB) of a PointCloud2 with x, y, z and rgb
    (FLOAT32 or UINT32 packed) fields at any offsets; missing rgb gives zeros."""
    by_name = {f.name: f for f in msg.fields}
    for name in ("x", "y", "z"):
        if name not in by_name:
            raise ValueError(f"point cloud has no '{name}' field (fields: {list(by_name)})")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "rgb"):
        f = by_name.get(name)
        if f is None:
            continue
        fmt = "u4" if name == "rgb" else _FIELD_DTYPES[f.datatype]
        names.append(name)
        formats.append(order + fmt)
        offsets.append(f.offset)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    n = msg.width * msg.height
    raw = np.frombuffer(msg.data, dtype=np.uint8)
    if msg.row_step * msg.height != raw.size or msg.point_step * msg.width > msg.row_step:
        raise ValueError(f"point cloud buffer of {raw.size} bytes does not fit {msg.width}x{msg.height} points of {msg.point_step} bytes")
    rows = raw.reshape(msg.height, msg.row_step)[:, : msg.point_step * msg.width]
    rec = np.ascontiguousarray(rows).reshape(-1).view(dt)[:n]
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    if "rgb" in names:
        rgb = rec["rgb"].astype(np.uint32)
        col = np.stack([(rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255], axis=1).astype(np.uint8)
    else:
        col = np.zeros((n, 3), np.uint8)
    return pts, col
