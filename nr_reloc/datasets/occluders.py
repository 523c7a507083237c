"""Changes pasted into any RGB-D frame, for the dynamic-robustness benchmark on real query frames
and for training the outlier class.

:func:`paste_occluders` adds textured 3-D shapes (boxes, ellipsoids, person-like figures) in front
of the camera of any RGB-D frame, with correct depth ordering, covering a requested fraction of the
frame's valid pixels: objects the map never saw. :func:`paste_moved_structure` pastes a patch of
mapped structure cut from another frame at a place where it is not, as moved furniture looks.
:func:`remove_foreground` takes what stands in front out of a rectangle and continues the surrounding
planes behind it, as the surfaces a removed object uncovers.

All three return a :class:`~nr_reloc.frame.MaskedFrame` whose ``changed_mask`` marks the
changed pixels. Occluders are built in the camera frame (x right, y down, z forward, metres).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from nr_reloc.camera import Intrinsics, pinhole_rays
from nr_reloc.datasets.shapes import Part, RayScene, RoomObject, person_parts, random_texture
from nr_reloc.frame import DatasetError, Frame, MaskedFrame
from nr_reloc.geometry import transform_points

_CAM_LIGHT = np.array([0.3, -0.6, -0.74]) / np.linalg.norm([0.3, -0.6, -0.74])


def _checked(frame: Frame, rng: np.random.Generator | int, coverage: Sequence[float], what: str,
             pose_for: str | None = None) -> tuple[float, float, np.random.Generator, np.ndarray, np.ndarray, int]:
    """The checks every generator here makes: (low, high) of ``coverage``, the Generator, the frame's
    depth (H, W) float32, its valid mask and count. ``pose_for`` (what the pose is needed for) makes a
    frame without a pose an error."""
    lo, hi = float(coverage[0]), float(coverage[1])
    if not 0.0 < lo <= hi < 1.0:
        raise ValueError(f"coverage must satisfy 0 < low <= high < 1, got {coverage}")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    if pose_for is not None and frame.T_world_cam is None:
        raise DatasetError(f"frame {frame.frame_id}: no pose, cannot tell {pose_for}")
    depth = np.asarray(frame.depth, dtype=np.float32)
    valid = depth > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise DatasetError(f"frame {frame.frame_id}: no valid depth, cannot measure the {what} coverage")
    return lo, hi, rng, depth, valid, n_valid


def _pixel_rays(intr: Intrinsics, H: int, W: int) -> np.ndarray:
    """(H, W, 3) float64 camera-frame ray of every pixel, scaled to z = 1 (a point is ray * depth)."""
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)


def _random_occluder(rng: np.random.Generator, intr: Intrinsics, z: float, name: str) -> RoomObject:
    """A textured shape centred on a random ray at depth ``z``, in camera coordinates (y down), sized
    to roughly a fifth of the image height before scaling."""
    kind = str(rng.choice(["box", "ellipsoid", "person"]))
    u = rng.uniform(0.15, 0.85) * intr.width
    v = rng.uniform(0.2, 0.8) * intr.height
    center = np.array([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
    extent = 0.2 * intr.height / intr.fy * z  # metres spanning ~20 % of the image height at depth z
    if kind == "person":
        h = 1.7
        # Figure frame: z up -> camera -y; scale so its height spans ~2 extents; centre at mid-height.
        parts = tuple(Part(p.shape, p.size, (p.center[0], p.center[1], p.center[2] - h / 2)).scaled(2 * extent / h)
                      for p in person_parts(h))
        R_up = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # figure z -> camera -y, figure y -> camera z
    else:
        dims = tuple(float(x) for x in extent * rng.uniform(0.6, 1.6, 3))
        parts = (Part(kind, dims),)
        R_up = np.eye(3)
    yaw = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    R_yaw = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # about the camera y axis (upright)
    tilt = rng.uniform(-0.3, 0.3)
    ct, st = np.cos(tilt), np.sin(tilt)
    R_tilt = np.array([[ct, -st, 0], [st, ct, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R_tilt @ R_yaw @ R_up
    T[:3, 3] = center
    return RoomObject(name, parts, T, random_texture(rng, scale=(0.02 * z, 0.08 * z)))


def _scaled_about_center(obj: RoomObject, s: float) -> RoomObject:
    return RoomObject(obj.name, tuple(p.scaled(s) for p in obj.parts), obj.T_world_obj, obj.texture)


def _max_scale(obj: RoomObject, min_depth: float = 0.15) -> float:
    """Largest scale about the object's origin keeping every part in front of the camera by ``min_depth``."""
    z0 = obj.T_world_obj[2, 3]
    reach = max(np.linalg.norm(np.asarray(p.center)) + np.linalg.norm(p.size) / 2 for p in obj.parts)
    return max((z0 - min_depth) / reach, 1e-3)


def paste_occluders(frame: Frame, rng: np.random.Generator | int, coverage: tuple[float, float] = (0.2, 0.4),
                    max_tries: int = 20) -> MaskedFrame:
    """Paste textured 3-D objects absent at mapping time in front of the camera of ``frame``.

    Shapes (boxes, ellipsoids, person-like figures; 1 to 3 of them) are ray-cast in the camera frame;
    a pixel takes the occluder's colour and depth where the occluder is nearer than the sensor's
    depth or the sensor had none. Their common scale is searched so that the occluded fraction of
    the frame's valid-depth pixels falls in ``coverage``.

    Args:
        frame: any RGB-D frame (e.g. a real 7-Scenes query frame); not modified.
        rng: a numpy Generator (or an int seed) choosing shapes, positions and textures.
        coverage: (low, high) fraction of valid pixels to cover, 0 < low <= high < 1.
        max_tries: fresh shape sets to try before giving up.
    Returns:
        MaskedFrame with the new colour and depth; ``changed_mask`` marks every pixel an occluder
        shows (ORed with the input's mask if it already is a MaskedFrame).
    Raises:
        DatasetError: the frame has no valid depth, or no shape set reached the coverage.
    """
    lo, hi, rng, depth, valid, n_valid = _checked(frame, rng, coverage, "occluder")
    intr = frame.intrinsics
    rays = pinhole_rays(np.eye(4), intr).reshape(-1, 6)
    # A coarse grid of every 4th pixel for the scale search; the final check is at full resolution.
    step = 4 if min(intr.width, intr.height) >= 64 and (depth[::4, ::4] > 0).sum() >= 100 else 1
    coarse = pinhole_rays(np.eye(4), intr)[::step, ::step].reshape(-1, 6)
    d_coarse = depth[::step, ::step].reshape(-1)
    v_coarse = d_coarse > 0
    target = rng.uniform(lo, hi)
    median_z = float(np.median(depth[valid]))

    def covered(objs: list[RoomObject], r: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t, col, key = RayScene(objs, range(len(objs))).cast(r, _CAM_LIGHT)
        vis = (key >= 0) & ((d <= 0) | (t < d))
        return vis, t, col

    for _ in range(max_tries):
        n = int(rng.integers(1, 4))
        z_hi = max(0.6, 0.85 * median_z)
        base = [_random_occluder(rng, intr, float(rng.uniform(min(0.5, z_hi * 0.7), z_hi)), f"occluder{i}")
                for i in range(n)]
        s_max = min(_max_scale(o) for o in base)
        s_lo, s_hi = 0.0, s_max

        last_full: list = []

        def frac(s: float, full: bool) -> float:
            objs = [_scaled_about_center(o, s) for o in base]
            if full:
                vis, t, col = covered(objs, rays, depth.reshape(-1))
                last_full[:] = [vis, t, col]
                return float((vis & valid.reshape(-1)).sum()) / n_valid
            vis, _, _ = covered(objs, coarse, d_coarse)
            return float((vis & v_coarse).sum()) / max(int(v_coarse.sum()), 1)

        if frac(s_max, False) < lo:
            continue
        for _ in range(14):
            mid = 0.5 * (s_lo + s_hi)
            if frac(mid, False) < target:
                s_lo = mid
            else:
                s_hi = mid
        s = 0.5 * (s_lo + s_hi)
        # Refine at full resolution (the coarse grid can be off by a few per cent).
        f_lo, f_hi = 0.0, s_max
        for _ in range(8):
            f = frac(s, True)
            if lo <= f <= hi:
                break
            if f < lo:
                f_lo = s
            else:
                f_hi = s
            s = 0.5 * (f_lo + f_hi)
        else:
            continue
        vis, t, col = last_full
        vis = vis.reshape(depth.shape)
        new_depth = np.where(vis, t.reshape(depth.shape), depth).astype(np.float32)
        new_color = np.where(vis[..., None], col.reshape(depth.shape + (3,)), frame.color).astype(np.uint8)
        mask = vis | (frame.changed_mask if isinstance(frame, MaskedFrame) else False)
        return MaskedFrame(new_color, new_depth, intr, None if frame.T_world_cam is None else frame.T_world_cam.copy(),
                           frame.frame_id, frame.timestamp, changed_mask=mask)
    raise DatasetError(
        f"frame {frame.frame_id}: could not place occluders covering {lo:.0%}-{hi:.0%} of its valid pixels "
        f"in {max_tries} tries"
    )


def paste_moved_structure(frame: Frame, sources: Sequence[Frame], rng: np.random.Generator | int,
                          coverage: tuple[float, float] = (0.1, 0.3), min_shift_m: float = 0.5,
                          max_tries: int = 20) -> MaskedFrame:
    """Paste into ``frame`` a patch of mapped structure cut from another frame, at a place where it is not.

    Where :func:`paste_occluders` adds objects the map never saw, this shows the map's own structure at a
    wrong place, as moved furniture does: a rectangle of one of ``sources`` (colour and depth) is cut
    around a random pixel, keeping the pixels at or in front of that pixel's surface (the object it hits,
    with its silhouette), and pasted at another position of ``frame``. The patch keeps its own geometry:
    each pixel keeps its distance from the camera along the shifted ray (the patch turned about the camera
    centre). A pasted pixel is kept only where its world point (under ``frame``'s pose) lies at least
    ``min_shift_m`` from where that structure really is (under the source's pose) and its depth differs
    from ``frame``'s own by more than 10 cm, so that the patch never shows mapped structure at its place.

    Args:
        frame: an RGB-D frame with a pose; not modified.
        sources: frames with poses to cut from (entries that are ``frame`` itself are skipped); the same
            size and intrinsics as ``frame``.
        rng: a numpy Generator (or an int seed) choosing the source, the patch and where it goes.
        coverage: (low, high) fraction of ``frame``'s valid pixels the patch covers, 0 < low <= high < 1.
        min_shift_m: least distance (metres) between a pasted point and its true place.
        max_tries: patches to try before giving up.
    Returns:
        MaskedFrame with the new colour and depth; ``changed_mask`` marks the pasted pixels (ORed with the
        input's mask if it already is a MaskedFrame).
    Raises:
        DatasetError: ``frame`` has no pose or no valid depth, no source fits, or no patch reached the coverage.
    """
    lo, hi, rng, depth, valid, n_valid = _checked(frame, rng, coverage, "pasted", "where pasted structure would be")
    H, W = depth.shape
    srcs = [s for s in sources if s is not frame and s.T_world_cam is not None and s.depth.shape == depth.shape
            and s.frame_id != frame.frame_id]
    if not srcs:
        raise DatasetError(f"frame {frame.frame_id}: no other frame with a pose and the same size to cut from")
    intr = frame.intrinsics
    ray = _pixel_rays(intr, H, W)
    ray_len = np.linalg.norm(ray, axis=-1)
    T_t = np.asarray(frame.T_world_cam, np.float64)
    target = rng.uniform(lo, hi)
    scale = 1.0  # grows or shrinks the patch towards the target coverage
    for _ in range(max_tries):
        src = srcs[int(rng.integers(0, len(srcs)))]
        sd = np.asarray(src.depth, dtype=np.float32)
        aspect = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        area = min(0.9 * H * W, scale * target * n_valid)
        ph = int(np.clip(round(np.sqrt(area / aspect)), 4, H - 1))
        pw = int(np.clip(round(np.sqrt(area * aspect)), 4, W - 1))
        r0, c0 = int(rng.integers(0, H - ph + 1)), int(rng.integers(0, W - pw + 1))  # cut here
        r1, c1 = int(rng.integers(0, H - ph + 1)), int(rng.integers(0, W - pw + 1))  # paste here
        patch_d = sd[r0:r0 + ph, c0:c0 + pw]
        seed_d = float(patch_d[ph // 2, pw // 2])
        if seed_d <= 0:
            continue
        keep = (patch_d > 0) & (patch_d <= 1.15 * seed_d)  # the seed's surface and what is in front of it
        dist = patch_d.astype(np.float64) * ray_len[r0:r0 + ph, c0:c0 + pw]
        new_d = dist / ray_len[r1:r1 + ph, c1:c1 + pw]
        new_pts = ray[r1:r1 + ph, c1:c1 + pw] * new_d[..., None]
        true_pts = ray[r0:r0 + ph, c0:c0 + pw] * patch_d[..., None].astype(np.float64)
        T_s = np.asarray(src.T_world_cam, np.float64)
        w_new = new_pts @ T_t[:3, :3].T + T_t[:3, 3]
        w_true = true_pts @ T_s[:3, :3].T + T_s[:3, 3]
        tgt_d = depth[r1:r1 + ph, c1:c1 + pw]
        keep &= np.linalg.norm(w_new - w_true, axis=-1) >= min_shift_m
        keep &= (tgt_d <= 0) | (np.abs(new_d - tgt_d) > 0.1)
        mask = np.zeros((H, W), bool)
        mask[r1:r1 + ph, c1:c1 + pw] = keep
        frac = float((mask & valid).sum()) / n_valid
        if not lo <= frac <= hi:
            scale *= float(np.clip(target / max(frac, 1e-3), 0.5, 2.0))
            continue
        new_depth = depth.copy()
        new_depth[r1:r1 + ph, c1:c1 + pw][keep] = new_d[keep].astype(np.float32)
        new_color = np.array(frame.color, dtype=np.uint8, copy=True)
        new_color[r1:r1 + ph, c1:c1 + pw][keep] = np.asarray(src.color)[r0:r0 + ph, c0:c0 + pw][keep]
        changed = mask | (frame.changed_mask if isinstance(frame, MaskedFrame) else False)
        return MaskedFrame(new_color, new_depth, intr, T_t.copy(), frame.frame_id, frame.timestamp, changed_mask=changed)
    raise DatasetError(f"frame {frame.frame_id}: could not paste moved structure covering {lo:.0%}-{hi:.0%} of its "
                       f"valid pixels in {max_tries} tries")


def _fit_planes(points: np.ndarray, rng: np.random.Generator, max_planes: int = 4, min_share: float = 0.1,
                hypotheses: int = 128) -> tuple[np.ndarray, float]:
    """Planes of (N,3) camera-frame points, found one after another by RANSAC (each refitted to its
    inliers by least squares and its inliers removed) while at least ``min_share`` of the points
    support one. Returns (K,4) ``(n, d)`` with ``n . x + d = 0``, ``|n| = 1``, oriented so that the
    camera centre lies on the positive side (``d > 0``), and the inlier band used (metres)."""
    out = []
    rest = np.asarray(points, np.float64)
    need = max(30, int(min_share * len(rest)))
    # Inlier band: about the depth noise of a structured-light or time-of-flight sensor there.
    tol = 0.01 + 0.01 * float(np.median(rest[:, 2])) if len(rest) else 0.0
    while len(out) < max_planes and len(rest) >= need:
        tri = rest[rng.integers(0, len(rest), (hypotheses, 3))]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-9
        if not ok.any():
            break
        n = n[ok] / norm[ok, None]
        d = -np.einsum("hk,hk->h", n, tri[ok, 0])
        support = np.abs(rest @ n.T + d) < tol  # (N, H)
        best = int(np.argmax(support.sum(axis=0)))
        inl = support[:, best]
        if inl.sum() < need:
            break
        c = rest[inl].mean(axis=0)
        nb = np.linalg.svd(rest[inl] - c, full_matrices=False)[2][2]
        db = -float(nb @ c)
        if db < 0:
            nb, db = -nb, -db
        inl = np.abs(rest @ nb + db) < tol
        out.append(np.append(nb, db))
        rest = rest[~inl]
    return np.array(out).reshape(-1, 4), tol


def remove_foreground(frame: Frame, rng: np.random.Generator | int, coverage: tuple[float, float] = (0.05, 0.3),
                      free_space: Callable[[np.ndarray], np.ndarray] | None = None, min_behind_m: float = 0.1,
                      max_tries: int = 20) -> MaskedFrame:
    """Replace what stands in front inside a rectangle of ``frame`` by the surfaces around it continued,
    as a removed or moved object leaves the surfaces behind it in view.

    A moved object uncovers surfaces no mapping frame saw; they look like the room (the same wall and
    floor) but lie where the map has nothing. The planes of the pixels around a random rectangle (a
    band of about a fortieth of the image) are found by RANSAC and continued behind it: a pixel of the
    rectangle whose ray meets one of them more than ``min_behind_m`` behind its observed surface is
    replaced by the nearest such meeting (inside a room the nearest surface behind an object is what
    its removal shows: the wall behind a cupboard, and the floor in front of that wall, meet at their
    corner). Where the replaced pixels reach a side of the rectangle, it would cut an object with a
    straight edge that no real removal leaves, so the rectangle grows on that side until the whole
    object is inside (a try fails when it still cuts after six steps). A replaced pixel takes the
    colour of the pixel mirrored across the nearest kept pixel (the surroundings' texture continued
    rather than smeared), and is kept only where ``free_space`` (when given) says its world point lies
    off the mapped structure, so that no surface the map has is shown as new.

    Args:
        frame: an RGB-D frame with a pose; not modified.
        rng: a numpy Generator (or an int seed) choosing the rectangles and the planes' samples.
        coverage: (low, high) fraction of ``frame``'s valid pixels replaced, 0 < low <= high < 1.
        free_space: maps (N,3) world points (metres) to (N,) bool, True off the mapped structure
            (e.g. no scene-model point within a few centimetres); None keeps every replaced pixel.
        min_behind_m: least depth (metres) a continued surface lies behind the observed one.
        max_tries: rectangles to try before giving up.
    Returns:
        MaskedFrame with the new colour and depth; ``changed_mask`` marks the replaced pixels (ORed
        with the input's mask if it already is a MaskedFrame).
    Raises:
        DatasetError: ``frame`` has no pose or no valid depth, or no rectangle reached the coverage.
    """
    if min_behind_m <= 0:
        raise ValueError(f"min_behind_m must be > 0, got {min_behind_m}")
    lo, hi, rng, depth, valid, n_valid = _checked(frame, rng, coverage, "removed",
                                                  "whether uncovered surfaces are mapped")
    H, W = depth.shape
    ray = _pixel_rays(frame.intrinsics, H, W)
    band = max(3, min(H, W) // 40)
    T = np.asarray(frame.T_world_cam, np.float64)
    target = rng.uniform(lo, hi)
    scale = 1.0
    for _ in range(max_tries):
        # Only what stands in front of a continued surface is replaced: start at twice the target area.
        box = _random_box(rng, H, W, 2.0 * scale * target * n_valid)
        got = _uncovered_whole(box, depth, valid, ray, band, rng, min_behind_m)
        if got is None:
            scale *= 0.7
            continue
        r, c, z = got
        if free_space is not None and len(z):
            off = np.asarray(free_space(transform_points(T, ray[r, c] * z[:, None])), bool)
            r, c, z = r[off], c[off], z[off]
        frac = len(z) / n_valid
        if not lo <= frac <= hi:
            scale *= float(np.clip(target / max(frac, 1e-3), 0.5, 2.0))
            continue
        return _with_uncovered(frame, depth, T, r, c, z)
    raise DatasetError(f"frame {frame.frame_id}: could not uncover background covering {lo:.0%}-{hi:.0%} of its "
                       f"valid pixels in {max_tries} tries")


def _random_box(rng: np.random.Generator, H: int, W: int, area: float) -> list[int]:
    """A random rectangle ``[r0, r1, c0, c1]`` (pixels) of an H x W image, aspect ratio in [0.5, 2],
    of about ``area`` pixels (at most 0.6 of the image)."""
    aspect = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    area = min(0.6 * H * W, area)
    ph = int(np.clip(round(np.sqrt(area / aspect)), 4, H - 2))
    pw = int(np.clip(round(np.sqrt(area * aspect)), 4, W - 2))
    r0, c0 = int(rng.integers(0, H - ph + 1)), int(rng.integers(0, W - pw + 1))
    return [r0, r0 + ph, c0, c0 + pw]


def _uncovered_whole(box: list[int], depth: np.ndarray, valid: np.ndarray, ray: np.ndarray, band: int,
                     rng: np.random.Generator, min_behind_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`_uncovered` of the rectangle ``box``, grown (up to six steps) on every side the replaced
    pixels reach until no object is cut; None when it has no planes or still cuts one."""
    H, W = depth.shape
    grow = band + max(box[1] - box[0], box[3] - box[2]) // 4
    for _ in range(6):
        got = _uncovered(box, depth, valid, ray, band, rng, min_behind_m)
        if got is None:
            return None
        r, c, z = got
        # A side the replaced pixels reach cuts an object (a straight edge through it, which no
        # real removal leaves): the rectangle grows there until the whole object is inside.
        cut = [box[0] > 0 and (r == box[0]).sum() >= 3, box[1] < H and (r == box[1] - 1).sum() >= 3,
               box[2] > 0 and (c == box[2]).sum() >= 3, box[3] < W and (c == box[3] - 1).sum() >= 3]
        if not any(cut):
            return got
        box = [max(0, box[0] - grow * cut[0]), min(H, box[1] + grow * cut[1]),
               max(0, box[2] - grow * cut[2]), min(W, box[3] + grow * cut[3])]
    return None


def _uncovered(box: list[int], depth: np.ndarray, valid: np.ndarray, ray: np.ndarray, band: int,
               rng: np.random.Generator, min_behind_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Pixels (rows, cols) of the box ``[r0, r1, c0, c1]`` whose ray meets a plane of the ``band``
    pixels around it more than ``min_behind_m`` behind the observed surface, and that depth (metres);
    None without planes. ``depth`` (H, W) metres, ``valid`` its (H, W) mask, ``ray`` (H, W, 3) the
    pixels' z = 1 camera rays."""
    H, W = depth.shape
    r0, r1, c0, c1 = box
    ring = np.zeros((H, W), bool)
    ring[max(0, r0 - band):r1 + band, max(0, c0 - band):c1 + band] = True
    ring[r0:r1, c0:c1] = False
    rp = np.flatnonzero((ring & valid).reshape(-1))
    if len(rp) < 30:
        return None
    rp = rp[rng.permutation(len(rp))[:2000]]
    ring_far = float(depth.reshape(-1)[rp].max())
    planes, tol = _fit_planes(ray.reshape(-1, 3)[rp] * depth.reshape(-1)[rp, None], rng)
    if len(planes) == 0:
        return None
    inside = np.zeros((H, W), bool)
    inside[r0:r1, c0:c1] = True
    r, c = np.nonzero(inside & valid)
    p_obs = ray[r, c] * depth[r, c, None]
    # A pixel on one of the surrounding planes is surroundings itself (a floor seen past a wall's
    # extension), not something standing in front.
    on_plane = (np.abs(p_obs @ planes[:, :3].T + planes[:, 3]) < tol).any(axis=1)
    nr = ray[r, c] @ planes[:, :3].T  # (M, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(nr < -1e-6, -planes[:, 3] / nr, np.inf)
    z = np.where(z > depth[r, c, None] + min_behind_m, z, np.inf).min(axis=1)
    # Nothing uncovered lies beyond the farthest of what surrounds it.
    hit = np.isfinite(z) & ~on_plane & (z <= 1.05 * ring_far)
    return r[hit], c[hit], z[hit]


def _with_uncovered(frame: Frame, depth: np.ndarray, T: np.ndarray, r: np.ndarray, c: np.ndarray, z: np.ndarray) -> MaskedFrame:
    """``frame`` with the pixels (rows ``r``, cols ``c``) at the uncovered depths ``z`` (metres), each
    coloured from the pixel mirrored across its nearest kept pixel (or that kept pixel where the
    mirror is replaced too); ``depth``: the frame's (H, W) float32 depth, ``T``: its (4,4) pose."""
    import cv2

    H, W = depth.shape
    color = np.asarray(frame.color, dtype=np.uint8)
    mask = np.zeros((H, W), bool)
    mask[r, c] = True
    new_depth = depth.copy()
    new_depth[r, c] = z.astype(np.float32)
    # Nearest kept pixel b of each replaced pixel p; the colour comes from 2b - p where that is kept.
    _, lab = cv2.distanceTransformWithLabels(mask.astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    kept = np.flatnonzero(~mask.reshape(-1))
    br, bc = np.divmod(kept[lab[r, c] - 1], W)
    mr, mc = np.clip(2 * br - r, 0, H - 1), np.clip(2 * bc - c, 0, W - 1)
    use_mirror = ~mask[mr, mc]
    new_color = color.copy()
    new_color[r, c] = color[np.where(use_mirror, mr, br), np.where(use_mirror, mc, bc)]
    changed = mask | (frame.changed_mask if isinstance(frame, MaskedFrame) else False)
    return MaskedFrame(new_color, new_depth, frame.intrinsics, T.copy(), frame.frame_id, frame.timestamp, changed_mask=changed)


__all__ = ["paste_moved_structure", "paste_occluders", "remove_foreground"]
