"""How far off a relocalized pose may be: the pose covariance and its 1-sigma summaries.

The reported covariance (6x6, ROS order x y z roll pitch yaw, metres and radians, world frame) is
the sum of two independent terms:

- the **frame term** (:func:`point_to_plane_covariance`): the Gauss-Newton Hessian of the
  point-to-plane residuals at the refined pose, scaled by the residual variance of the inlier
  correspondences. It says what the geometry of this view constrains: a view of a wall and the
  floor, or of a corridor, leaves a direction free and gets a large sigma along it.
- the **map term** (:class:`MapConsistency`): how well the map agrees with its own recorded poses,
  measured when the map is built on mapping frames held out of fusion (refined from their recorded
  pose against the scene model; the spread of the shifts, per world axis). A query's error falls
  on the axes its own view leaves loose, not on those of the held-out frames, so each block of the
  term is isotropic: its largest axis on every axis. Where a map lacks it (maps built before it
  existed) a fixed floor stands in.

Errors are compared with the covariance in the same world-frame linearization the Hessian uses:
position error = estimated minus true camera centre; rotation error = rotation vector of
``R_est R_true^T`` (:func:`pose_error_vectors`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from nr_reloc.config import Config, option
from nr_reloc.geometry import voxel_keys
from nr_reloc.ransac import twist_covariance_to_ros

#: chi-square 95 % quantile with 3 degrees of freedom (the position or rotation ellipsoid)
CHI2_3DOF_95 = 7.814727903251178
#: covariance reported when the Hessian cannot be inverted (no constraint at all)
UNCONSTRAINED = 1e3


def point_to_plane_covariance(q_world: np.ndarray, s_world: np.ndarray, n_world: np.ndarray, T_world_cam: np.ndarray,
                              cluster_size: float = 0.0) -> tuple[np.ndarray, float]:
    """Pose covariance of a point-to-plane fit from its inlier correspondences.

    With ``cluster_size`` 0 the residuals are taken as independent: ``sigma_r^2 H^-1``. They are
    not, on a fused model: blur, sensor depth bias and objects moved since mapping make whole
    patches of a frame misfit together, and counting each point as a constraint of its own
    claims millimetres where the pose is off by centimetres. With ``cluster_size`` > 0 the
    covariance is the cluster-robust (sandwich) estimate ``H^-1 (sum_c g_c g_c^T) H^-1`` with
    ``g_c = sum_{i in c} J_i^T r_i`` over world cells ``c`` of that size: residuals may correlate
    freely within a cell, and a patch that pulls the pose one way shows up in it.

    Args:
        q_world: (N,3) frame points under the refined pose, world metres.
        s_world: (N,3) their corresponding model points, world metres.
        n_world: (N,3) unit model normals at ``s_world``.
        T_world_cam: (4,4) the refined pose (the twist is taken about the world origin, then
            moved to the camera centre by :func:`nr_reloc.ransac.twist_covariance_to_ros`).
        cluster_size: cell size of the sandwich estimate, metres (0 = independent residuals).
    Returns:
        ((6,6) ROS-order covariance, residual standard deviation in metres). With fewer than 7
        correspondences the covariance is ``UNCONSTRAINED`` times the identity; a direction the
        correspondences do not constrain gets the variance ``UNCONSTRAINED``.
    """
    q = np.asarray(q_world, np.float64)
    n = np.asarray(n_world, np.float64)
    if len(q) < 7:
        return np.eye(6) * UNCONSTRAINED, float("nan")
    r = np.einsum("ij,ij->i", n, q - np.asarray(s_world, np.float64))
    # Left world twist: dr/dt = n, dr/dw = q x n.
    jac = np.concatenate([n, np.cross(q, n)], axis=1)
    hess = jac.T @ jac
    sigma2 = max(float(r @ r) / max(len(r) - 6, 1), 1e-10)
    if not np.all(np.isfinite(hess)):
        return np.eye(6) * UNCONSTRAINED, float(np.sqrt(sigma2))
    # Invert along the Hessian's eigenvectors: a direction the view leaves free (a corridor's
    # axis) has a (near-)zero eigenvalue and gets the variance UNCONSTRAINED, while the
    # directions the view does constrain keep theirs.
    lam, vec = np.linalg.eigh(0.5 * (hess + hess.T))
    free = lam <= sigma2 / UNCONSTRAINED
    inv = np.where(free, 0.0, 1.0 / np.where(free, 1.0, lam))
    h_pinv = (vec * inv) @ vec.T
    if cluster_size > 0:
        _, label = np.unique(voxel_keys(q, cluster_size), return_inverse=True)
        label = label.reshape(-1)
        jr = jac * r[:, None]
        g = np.stack([np.bincount(label, weights=jr[:, i]) for i in range(6)], axis=1)
        n_c = len(g)
        # Small-sample correction of the cluster-robust estimate (as in Liang-Zeger / CR1).
        meat = (g.T @ g) * (n_c / max(n_c - 6, 1))
        cov_xi = h_pinv @ meat @ h_pinv
    else:
        cov_xi = sigma2 * h_pinv
    cov_xi = cov_xi + (vec[:, free] * UNCONSTRAINED) @ vec[:, free].T
    cov = twist_covariance_to_ros(cov_xi, T_world_cam)
    w, v = np.linalg.eigh(cov)
    return (v * np.clip(w, 0.0, UNCONSTRAINED)) @ v.T, float(np.sqrt(sigma2))


def alternatives_covariance(alternatives: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(6,6) ROS-order second moment of other acceptable poses about the chosen one.

    Args:
        alternatives: (K,4,4) refined poses that also passed the acceptance test (K may be 0).
        T_world_cam: (4,4) the chosen pose.
    Returns:
        ``mean_k e_k e_k^T`` with ``e_k`` = (position difference m, rotation vector rad) of
        alternative k against the chosen pose, world axes; zeros when there is none.
    """
    alts = np.asarray(alternatives, np.float64).reshape(-1, 4, 4)
    if len(alts) == 0:
        return np.zeros((6, 6))
    e = np.array([np.concatenate(pose_error_vectors(a, T_world_cam)) for a in alts])
    return e.T @ e / len(e)


def sigmas(cov: np.ndarray) -> tuple[float, float]:
    """1-sigma position (m) and rotation (deg) of a ROS-order (6,6) covariance along its worst
    direction (square root of the largest eigenvalue of the position / rotation block)."""
    c = np.asarray(cov, np.float64)
    pos = float(np.sqrt(max(np.linalg.eigvalsh(c[:3, :3]).max(), 0.0)))
    rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(c[3:, 3:]).max(), 0.0))))
    return pos, rot


def pose_error_vectors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) position error (m, world) and (3,) rotation error vector (rad, world axes) of an estimate."""
    T_est = np.asarray(T_est, np.float64)
    T_true = np.asarray(T_true, np.float64)
    dR = T_est[:3, :3] @ T_true[:3, :3].T
    u, _, vt = np.linalg.svd(dR)
    dR = u @ vt  # recorded poses are orthonormal only to ~1e-4
    return T_est[:3, 3] - T_true[:3, 3], Rotation.from_matrix(dR).as_rotvec()


def nees(error: np.ndarray, cov3: np.ndarray) -> float:
    """Normalized estimation error squared ``e^T C^-1 e`` of a (3,) error under a (3,3) covariance."""
    e = np.asarray(error, np.float64)
    try:
        return float(e @ np.linalg.solve(np.asarray(cov3, np.float64), e))
    except np.linalg.LinAlgError:
        return float("inf")


@dataclass
class MapConsistency:
    """How far a map's own held-out mapping frames move when refined against it from their recorded pose.

    Attributes:
        n_frames: distinct held-out frames whose refinement was accepted (the spread is over these).
        n_tried: held-out frames refined (accepted or not).
        position_sigma_m: (3,) root mean square shift of the camera centre per world axis, metres
            (over every accepted refinement: a frame is refined once per design).
        rotation_sigma_deg: (3,) root mean square rotation about each world axis, degrees.
        shifts: per accepted refinement ``{"frame_id", "shift_m", "rotation_deg"}`` (norms) and,
            where measured, ``"nearest_map_camera_m"``: the view distance (:func:`view_distance`)
            of the frame's recorded pose from the nearest camera its model was fused from.
        disagreeing: ids of frames whose shift exceeds the build's warning limits.
        rejected: ids of held-out frames whose refinement from the recorded pose failed the
            acceptance test (their part of the scene is not seen well enough by the other frames).
        source: ``"held_out_frames"`` (measured at map build) or ``"fixed_floor"`` (a stand-in).
        distance_model: how the mean square shift grows with the view distance ``d`` (m) from
            the nearest fused camera, ``a + b d^2``: ``{"position": [a m^2, b m^2/m^2], "rotation":
            [a deg^2, b deg^2/m^2], "mean_d2": mean d^2 of the shifts, "max_distance_m"}``; None
            when the distances were not measured (maps built before) or fewer than 5 shifts.
        map_camera_centres_m: (M,3) camera centres of the frames the map was fused from, world
            metres, thinned (:func:`thin_cameras`; empty when not recorded).
        map_camera_axes: (M,3) their unit optical axes (world; empty in maps built before them:
            distances are then between centres alone).
        view_depth_m: metres a turn of one radian counts for in the view distance: the median
            depth the held-out frames observe (0 = centre distance alone).
        stretch_position_sigma_m / stretch_rotation_sigma_deg: (3,) the same RMS per world axis
            when the held-out frames are checked against a model fused from the other contiguous
            stretches of the path (``consistency.contiguous_design``), or None. A query recorded
            on another stretch (later, or from the other end of the path) is off the map by the
            drift of the recorded poses between stretches; neither the blocks' spread nor its
            growth with view distance sees it, since revisited places are close in view distance.
            The map term takes the larger of the two per axis, then each block's largest axis.
        stretch_frames: held-out frames that spread is over (0 without it).
    """

    n_frames: int
    n_tried: int
    position_sigma_m: tuple[float, float, float]
    rotation_sigma_deg: tuple[float, float, float]
    shifts: list[dict[str, Any]] = field(default_factory=list)
    disagreeing: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    source: str = "held_out_frames"
    distance_model: dict[str, Any] | None = None
    map_camera_centres_m: list[list[float]] = field(default_factory=list)
    map_camera_axes: list[list[float]] = field(default_factory=list)
    view_depth_m: float = 0.0
    stretch_position_sigma_m: tuple[float, float, float] | None = None
    stretch_rotation_sigma_deg: tuple[float, float, float] | None = None
    stretch_frames: int = 0

    def __post_init__(self) -> None:
        self._centres = np.asarray(self.map_camera_centres_m, np.float64).reshape(-1, 3)
        axes = np.asarray(self.map_camera_axes, np.float64).reshape(-1, 3)
        self._axes = axes if len(axes) == len(self._centres) else None

    @classmethod
    def fixed_floor(cls, position_sigma_m: float, rotation_sigma_deg: float) -> "MapConsistency":
        """The stand-in for maps without a measured consistency: the same sigma on every axis."""
        return cls(0, 0, (position_sigma_m,) * 3, (rotation_sigma_deg,) * 3, source="fixed_floor")

    @classmethod
    def from_shifts(cls, frame_ids: list[str], shifts_m: np.ndarray, rotvecs_rad: np.ndarray, n_tried: int,
                    rejected: list[str], warn_distance_m: float, warn_angle_deg: float, distances_m: np.ndarray | None = None,
                    map_cameras: np.ndarray | None = None, frame_covariances: np.ndarray | None = None,
                    view_depth_m: float = 0.0) -> "MapConsistency":
        """Spread of accepted shifts: (K,3) camera-centre shifts (m) and (K,3) rotation vectors
        (rad), world axes, of K refinements of the frames ``frame_ids`` (an id may repeat: one
        frame refined in several designs); the frames beyond the warning limits are listed as
        disagreeing. With ``distances_m`` ((K,) view distances, m, from the nearest fused camera
        at ``view_depth_m``) the growth of the spread with distance is fitted
        (:func:`fit_distance_model`); ``map_cameras`` ((M,4,4) T_world_cam of the fused frames)
        are stored for the query's distance.

        With ``frame_covariances`` ((K,6,6) ROS order: the frame term each refinement reported)
        the part of the spread those refinements' own noise explains is taken out: a query's
        covariance adds its own frame term to the map term, and a map term that still held the
        held-out frames' noise would count it twice. Per axis (and in the distance model) the
        mean square shift minus the mean frame variance is kept, at no less than a tenth of the
        mean square shift."""
        t = np.asarray(shifts_m, np.float64).reshape(-1, 3)
        w = np.degrees(np.asarray(rotvecs_rad, np.float64).reshape(-1, 3))
        if len(t) == 0:
            raise ValueError("no held-out frame was refined successfully: the map's consistency cannot be estimated")
        vt = np.zeros_like(t)
        vw = np.zeros_like(w)
        if frame_covariances is not None:
            fc = np.asarray(frame_covariances, np.float64).reshape(-1, 6, 6)
            vt = np.clip(np.diagonal(fc[:, :3, :3], axis1=1, axis2=2), 0.0, None)
            vw = np.degrees(np.sqrt(np.clip(np.diagonal(fc[:, 3:, 3:], axis1=1, axis2=2), 0.0, None))) ** 2
        # RMS about zero, not the standard deviation: a common offset is as much an error of the
        # map against its recorded poses as scatter is.
        pos = tuple(float(x) for x in np.sqrt(_less_noise(np.mean(t**2, axis=0), np.mean(vt, axis=0))))
        rot = tuple(float(x) for x in np.sqrt(_less_noise(np.mean(w**2, axis=0), np.mean(vw, axis=0))))
        tn = np.linalg.norm(t, axis=1)
        wn = np.linalg.norm(w, axis=1)
        d = None if distances_m is None else np.asarray(distances_m, np.float64).reshape(-1)
        rows = []
        for i, (f, a, b) in enumerate(zip(frame_ids, tn, wn)):
            row = {"frame_id": f, "shift_m": round(float(a), 5), "rotation_deg": round(float(b), 4)}
            if d is not None:
                row["nearest_map_camera_m"] = round(float(d[i]), 4)
            if frame_covariances is not None:
                row["frame_sigma_m"] = round(float(np.sqrt(vt[i].sum())), 5)
                row["frame_sigma_deg"] = round(float(np.sqrt(vw[i].sum())), 4)
            rows.append(row)
        off = list(dict.fromkeys(f for f, a, b in zip(frame_ids, tn, wn) if a > warn_distance_m or b > warn_angle_deg))
        model = fit_distance_model(d, tn, wn, vt.sum(axis=1), vw.sum(axis=1)) if d is not None else None
        centres, axes = (np.zeros((0, 3)), np.zeros((0, 3))) if map_cameras is None else thin_cameras(map_cameras)
        return cls(len(set(frame_ids)), int(n_tried), pos, rot, rows, off, list(rejected), distance_model=model,
                   map_camera_centres_m=centres.round(4).tolist(), map_camera_axes=axes.round(4).tolist(),
                   view_depth_m=float(view_depth_m) if axes.size else 0.0)

    def with_stretch(self, stretch: "MapConsistency") -> "MapConsistency":
        """This estimate with ``stretch`` (the same frames held out as contiguous stretches of the
        path) as its stretch spread."""
        return replace(self, stretch_position_sigma_m=tuple(stretch.position_sigma_m),
                       stretch_rotation_sigma_deg=tuple(stretch.rotation_sigma_deg), stretch_frames=int(stretch.n_frames))

    def nearest_map_camera_m(self, pose: np.ndarray | None) -> float | None:
        """View distance (m, :func:`view_distance`) of a (4,4) T_world_cam from the nearest camera
        the map was fused from (a (3,) camera centre: centre distance alone), or None when the map
        does not record them."""
        if pose is None or len(self._centres) == 0:
            return None
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4) or self._axes is None:
            return view_distance(pose.reshape(-1)[:3] if pose.shape != (4, 4) else pose[:3, 3], None, self._centres, None, 0.0)
        return view_distance(pose[:3, 3], pose[:3, 2], self._centres, self._axes, self.view_depth_m)

    def distance_factors(self, pose: np.ndarray | None) -> tuple[float, float]:
        """(position, rotation) variance factors at a (4,4) T_world_cam (or a (3,) camera centre):
        the fitted mean square shift at its distance from the map's cameras over the one at the
        held-out frames' mean (1 at that mean, more farther out, down to the model's intercept
        close to a mapping camera; the rotation factor is never below the position factor);
        (1, 1) without a distance model or pose."""
        d = self.nearest_map_camera_m(pose)
        return (1.0, 1.0) if d is None or not self.distance_model else self._variance_ratios(d)

    def sigma_growth(self, distance_m: float) -> tuple[float, float] | None:
        """(position, rotation) factor of the map term's sigma at ``distance_m`` from the nearest
        mapping camera over the one at the held-out frames' mean distance; None without a model."""
        if not self.distance_model:
            return None
        fp, fr = self._variance_ratios(distance_m)
        return float(np.sqrt(fp)), float(np.sqrt(fr))

    def _variance_ratios(self, distance_m: float) -> tuple[float, float]:
        m = self.distance_model
        m2 = float(m["mean_d2"])
        # A spread of exactly zero (no shift at all) stays zero at every distance.
        pos, rot = (float((a + b * distance_m**2) / (a + b * m2)) if a + b * m2 > 0 else 1.0
                    for a, b in (m["position"], m["rotation"]))
        # The rotation spread grows at least as the position spread does: a map that misplaces
        # surfaces far from its cameras misorients a view of them as much. The held-out frames sit
        # close to the mapping cameras, and from a handful of them the rotation slope can come out
        # flat where the position slope already shows the growth (then queries farther out get a
        # rotation sigma that stays at the held-out frames' while their errors triple).
        return pos, max(rot, pos)

    def covariance(self, pose: np.ndarray | None = None, per_axis: bool = False) -> np.ndarray:
        """(6,6) diagonal ROS-order covariance of the map term, metres and radians: the measured
        mean square shifts, at ``pose`` ((4,4) T_world_cam, or its (3,) camera centre) times
        :meth:`distance_factors`, per axis at least the stretch spread's mean square shift; then,
        unless ``per_axis``, every axis of a block (position, rotation) at the block's largest.

        Isotropic, because which world axes the held-out frames' shifts fall on says little about
        a query's: that depends on which way each view looks. Split the other way, 7-Scenes
        redkitchen's held-out rotation spread is largest about x (0.66 deg) where the queries'
        errors are largest about y and z (0.68 / 0.60 deg RMS), and its 95 % ellipsoid held 0.71
        of the rotation errors per axis against 0.98 isotropic (bench/README.md, *Map consistency
        designs*).

        The estimate itself (at its largest axis), not a confidence bound on it: a ROS covariance is the expected second
        moment of the error. (Taking the 95 % upper bound for the number of frames made up for
        the growth with distance before it was modelled; with it, every 7-Scenes set but one
        was covered at 0.98-1.00 and NEES fell to 1.1-2.8.)
        """
        return self.covariance_at(self.nearest_map_camera_m(pose) if pose is not None else None, per_axis)

    def covariance_at(self, distance_m: float | None, per_axis: bool = False) -> np.ndarray:
        """:meth:`covariance` of a pose at view distance ``distance_m`` (m) from the nearest mapping
        camera (None: at the held-out frames' mean)."""
        fp, fr = (1.0, 1.0) if distance_m is None or not self.distance_model else self._variance_ratios(distance_m)
        var = np.array([fp * s**2 for s in self.position_sigma_m] + [fr * np.radians(s) ** 2 for s in self.rotation_sigma_deg])
        if self.stretch_position_sigma_m is not None and self.stretch_rotation_sigma_deg is not None:
            # Which way a query differs from the map's frames (between fused neighbours, or from
            # another stretch) is not known at query time: the larger.
            var = np.maximum(var, np.r_[np.square(self.stretch_position_sigma_m), np.radians(self.stretch_rotation_sigma_deg) ** 2])
        if not per_axis:
            var = np.repeat([var[:3].max(), var[3:].max()], 3)
        return np.diag(var)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MapConsistency":
        """From the manifest's ``consistency`` section (:meth:`to_dict`)."""
        return cls(int(d["n_frames"]), int(d.get("n_tried", d["n_frames"])), tuple(float(x) for x in d["position_sigma_m"]),
                   tuple(float(x) for x in d["rotation_sigma_deg"]), list(d.get("shifts", [])), list(d.get("disagreeing", [])),
                   list(d.get("rejected", [])), str(d.get("source", "held_out_frames")), d.get("distance_model"),
                   [list(map(float, c)) for c in d.get("map_camera_centres_m", [])],
                   [list(map(float, c)) for c in d.get("map_camera_axes", [])], float(d.get("view_depth_m", 0.0)),
                   _triple(d.get("stretch_position_sigma_m")), _triple(d.get("stretch_rotation_sigma_deg")),
                   int(d.get("stretch_frames", 0)))

    def summary_line(self) -> str:
        """One line for logs and the CLI."""
        p = " / ".join(f"{100 * s:.1f}" for s in self.position_sigma_m)
        r = " / ".join(f"{s:.2f}" for s in self.rotation_sigma_deg)
        line = f"map consistency over {self.n_frames} held-out frames: position {p} cm, rotation {r} deg (x / y / z)"
        g = self.sigma_growth(0.5)
        if g is not None:
            line += (f"; at 0.5 m (view distance, 1 rad = {self.view_depth_m:.2f} m) from the nearest mapping camera "
                     f"x{g[0]:.2f} / x{g[1]:.2f} (held-out frames up to {float(self.distance_model['max_distance_m']):.2f} m)")
        if self.stretch_position_sigma_m is not None and self.stretch_rotation_sigma_deg is not None:
            p = " / ".join(f"{100 * s:.1f}" for s in self.stretch_position_sigma_m)
            r = " / ".join(f"{s:.2f}" for s in self.stretch_rotation_sigma_deg)
            line += f"; against the other stretches of the path ({self.stretch_frames} frames) {p} cm, {r} deg"
        return line


def _triple(v) -> tuple[float, float, float] | None:
    return None if v is None else tuple(float(x) for x in v)  # type: ignore[return-value]


def view_distance(centre: np.ndarray, axis: np.ndarray | None, centres: np.ndarray, axes: np.ndarray | None,
                  view_depth_m: float) -> float:
    """How far a camera's view is from the nearest of K others, metres: centre distance plus
    ``view_depth_m`` times the angle between the optical axes (radians), minimized over the K.

    A camera turned by an angle at the same place sees surfaces at depth ``z`` displaced by about
    ``z`` times that angle, as far as a camera moved by that much would: the map is checked
    (held-out frames) and trusted (queries) by what is seen, not where from. With ``axis`` or
    ``axes`` None, or ``view_depth_m`` 0, the centre distance alone.

    Args:
        centre: (3,) world camera centre; axis: (3,) its unit optical axis (world).
        centres: (K,3) world camera centres; axes: (K,3) their unit optical axes.
    Returns:
        The distance (inf when K is 0).
    """
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    if len(c) == 0:
        return float("inf")
    d = np.sqrt(np.sum((c - np.asarray(centre, np.float64)) ** 2, axis=1))
    if axis is not None and axes is not None and view_depth_m > 0:
        cos = np.clip(np.asarray(axes, np.float64).reshape(-1, 3) @ np.asarray(axis, np.float64), -1.0, 1.0)
        d = d + view_depth_m * np.arccos(cos)
    return float(d.min())


def fit_distance_model(distances_m: np.ndarray, shift_m: np.ndarray, rotation_deg: np.ndarray,
                       frame_var_m2: np.ndarray | None = None, frame_var_deg2: np.ndarray | None = None) -> dict[str, Any] | None:
    """Least-squares fit of the squared shift norms against the squared distance from the nearest
    fused camera, ``|shift|^2 = a + b d^2`` with ``a, b >= 0``, for position (m) and rotation (deg).

    ``frame_var_m2`` / ``frame_var_deg2`` ((K,) traces of each refinement's own frame-term
    variance, m^2 / deg^2) are subtracted from the squared norms first (see
    :meth:`MapConsistency.from_shifts`). The intercept is kept at no less than a tenth of the
    mean square shift, so that a pose right at a mapping camera keeps a map term. Returns None
    with fewer than 5 finite shifts.
    """
    from scipy.optimize import nnls

    d = np.asarray(distances_m, np.float64)
    ok = np.isfinite(d)
    if ok.sum() < 5:
        return None
    d2 = d[ok] ** 2
    out: dict[str, Any] = {"mean_d2": float(np.mean(d2)), "max_distance_m": float(np.sqrt(d2.max()))}
    a_mat = np.stack([np.ones_like(d2), d2], axis=1)
    noise = [np.zeros(len(d)) if v is None else np.asarray(v, np.float64).reshape(-1) for v in (frame_var_m2, frame_var_deg2)]
    for name, y_all, v in (("position", np.asarray(shift_m, np.float64) ** 2, noise[0]),
                           ("rotation", np.asarray(rotation_deg, np.float64) ** 2, noise[1])):
        floor = 0.1 * float(np.mean(y_all[ok]))
        y = y_all[ok] - v[ok]
        (a, b), _ = nnls(a_mat, y)
        if a < floor:  # refit the slope with the intercept held at the floor
            b = max(0.0, float(np.dot(d2, y - floor) / max(np.dot(d2, d2), 1e-300)))
            a = floor
        out[name] = [float(a), float(b)]
    return out


def _less_noise(mean_square: np.ndarray, mean_noise: np.ndarray) -> np.ndarray:
    """Mean square shift less the refinements' mean own variance, kept at a tenth of the mean square or more."""
    return np.maximum(mean_square - mean_noise, 0.1 * mean_square)


def thin_cameras(poses: np.ndarray, cell_m: float = 0.01, cell_axis: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """((M,3) camera centres, (M,3) unit optical axes) of (N,4,4) T_world_cam, one kept (first in
    order) per ``cell_m`` cell of the centre and ``cell_axis`` cell of the axis (about a degree);
    poses with non-finite entries dropped."""
    p = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    p = p[np.all(np.isfinite(p), axis=(1, 2))]
    if len(p) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    c, z = p[:, :3, 3], p[:, :3, 2]
    key = np.concatenate([np.floor(c / cell_m), np.floor(z / cell_axis)], axis=1).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    keep = np.sort(first)
    return c[keep], z[keep]


UNCERTAIN_ACTIONS = ("fail", "flag")


@dataclass
class ConfidenceConfig(Config):
    """What the relocalizer does with a pose whose covariance says it is too uncertain to use.

    A pose in a view that constrains every direction stays far below the default position limit;
    beyond it a robot's initial pose is of little use. Flagging (not failing) is the default: the
    few right poses above the limit would otherwise count as failures."""

    max_position_sigma_m: float = option(0.10, "a pose whose 1-sigma position (worst direction, sigmas()) exceeds this, "
                                         "metres, is too uncertain (0 = no limit)", ge=0)
    max_rotation_sigma_deg: float = option(0.0, "likewise for the 1-sigma rotation, degrees (0 = no limit)", ge=0)
    on_uncertain: str = option("flag", "fail: report such a pose as a failure with the reason (the pose kept for "
                               "diagnostics); flag: report it as a success with uncertain set", choices=UNCERTAIN_ACTIONS)

    def too_uncertain(self, position_sigma_m: float, rotation_sigma_deg: float) -> str | None:
        """The reason a pose with these sigmas is too uncertain, or None."""
        if self.max_position_sigma_m > 0 and not position_sigma_m <= self.max_position_sigma_m:
            return f"pose too uncertain: 1-sigma position {100 * position_sigma_m:.1f} cm > {100 * self.max_position_sigma_m:.1f} cm"
        if self.max_rotation_sigma_deg > 0 and not rotation_sigma_deg <= self.max_rotation_sigma_deg:
            return f"pose too uncertain: 1-sigma rotation {rotation_sigma_deg:.2f} deg > {self.max_rotation_sigma_deg:.2f} deg"
        return None
