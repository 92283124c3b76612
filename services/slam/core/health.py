"""Failure detection for LIDAR-inertial odometry: tracking, degraded or lost, with a reason.

Four families of checks, after registration and before the map update:

- *support*: enough points in range and enough scan-to-map correspondences (``lost`` below);
- *fit*: the RMS point-to-plane residual against the map voxels (``degraded`` above);
- *geometry*: observability of the pose directions, from the eigenvalues of the translation
  and rotation blocks of the registration's information matrix (Zhang, Kaess and Singh, ICRA
  2016, "On degeneracy of optimization-based state estimation problems").  A ground plane alone
  leaves x, y and yaw unconstrained; a corridor leaves its axis; both read as ``degraded``;
- *consistency*: registration against the IMU prediction (``degraded`` beyond a bound).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class Health(StrEnum):
    """Tracking health carried by ``pose/estimate``."""

    TRACKING = "tracking"
    DEGRADED = "degraded"
    LOST = "lost"


_ORDER = {Health.TRACKING: 0, Health.DEGRADED: 1, Health.LOST: 2}


@dataclass(frozen=True)
class AlignmentQuality:
    """Scan-to-map fit of one registered scan.

    Attributes
    ----------
    n_source
        Points the fit was measured on (down-sampled source).
    n_correspondences
        Source points with a map voxel mean within the correspondence bound.
    rms_m
        RMS point-to-plane distance of those correspondences, m (``inf`` when none).
    translation_ratio
        Weakest over strongest eigenvalue of the translation block of the registration
        information matrix (1: isotropic, 0: a direction unconstrained).
    translation_weakest
        (3,) world-frame unit direction of the weakest translation eigenvalue.
    rotation_ratio
        The same ratio for the rotation block.
    """

    n_source: int
    n_correspondences: int
    rms_m: float
    translation_ratio: float = 0.0
    translation_weakest: FloatArray = field(default_factory=lambda: np.zeros(3))
    rotation_ratio: float = 0.0

    @property
    def inlier_fraction(self) -> float:
        """Correspondences over source points (0 when there are no source points)."""
        return self.n_correspondences / self.n_source if self.n_source else 0.0


def _ratio(block: FloatArray) -> tuple[float, FloatArray]:
    w, v = np.linalg.eigh(0.5 * (block + block.T))
    if not np.all(np.isfinite(w)) or w[-1] <= 0.0:
        return 0.0, v[:, 0]
    return float(max(w[0], 0.0) / w[-1]), v[:, 0]


def assess_alignment(
    source: npt.ArrayLike,
    pose: npt.ArrayLike,
    hessian: npt.ArrayLike,
    map_points: npt.ArrayLike,
    map_covariances: npt.ArrayLike,
    max_distance_m: float,
) -> AlignmentQuality:
    """Measure how well a registered scan fits the map and what its geometry constrains.

    Parameters
    ----------
    source
        (M, 3) m, down-sampled scan points, sensor frame.
    pose
        (4, 4) registered sensor -> world pose.
    hessian
        (6, 6) registration information, ``(rx, ry, rz, tx, ty, tz)``, sensor frame.
    map_points, map_covariances
        (P, 3) m and (P, 3, 3) m^2: map voxel means and covariances, world frame (before this
        scan is inserted); a voxel's plane normal is its covariance's least axis.
    max_distance_m
        Correspondence bound, m.
    """
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(pose, dtype=np.float64).reshape(4, 4)
    mp = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    mc = np.asarray(map_covariances, dtype=np.float64).reshape(-1, 3, 3)
    if len(src) == 0 or len(mp) == 0:
        return AlignmentQuality(len(src), 0, float("inf"))
    # scipy is a ground/slam dependency: importing it at module level would drag it into every
    # process that loads the service registry (the onboard, which runs on base packages only).
    from scipy.spatial import cKDTree

    world = src @ T[:3, :3].T + T[:3, 3]
    dist, idx = cKDTree(mp).query(world, k=1, distance_upper_bound=max_distance_m)
    inlier = np.isfinite(dist)
    n_corr = int(inlier.sum())
    if n_corr == 0:
        return AlignmentQuality(len(src), 0, float("inf"))
    j = idx[inlier]
    # Point-to-plane: a voxel mean is not a surface point, its plane is.  Normals only for the
    # voxels matched (a batched 3x3 eigh over the whole map costs more than the rest).
    uniq, inv = np.unique(j, return_inverse=True)
    normals = np.linalg.eigh(mc[uniq])[1][:, :, 0][inv]
    r = np.einsum("ij,ij->i", world[inlier] - mp[j], normals)
    rms = float(np.sqrt(np.mean(r * r)))
    H = np.asarray(hessian, dtype=np.float64).reshape(6, 6)
    rot_ratio, _ = _ratio(H[:3, :3])
    tr_ratio, tr_dir = _ratio(H[3:, 3:])
    return AlignmentQuality(len(src), n_corr, rms, tr_ratio, T[:3, :3] @ tr_dir, rot_ratio)


@dataclass(frozen=True)
class HealthThresholds:
    """Bounds of :func:`classify`; see :class:`~services.slam.core.config.SlamParams`."""

    min_points: int = 200
    min_correspondences: int = 100
    min_inlier_fraction: float = 0.3
    max_rms_m: float = 0.25
    min_translation_ratio: float = 0.02
    min_rotation_ratio: float = 0.005
    max_imu_translation_m: float = 0.3
    max_imu_rotation_rad: float = 0.087


@dataclass
class HealthReport:
    """Worst health found and every reason for it."""

    health: Health = Health.TRACKING
    reasons: list[str] = field(default_factory=list)

    def flag(self, health: Health, reason: str) -> None:
        """Record ``reason``; keep the worst health seen."""
        if _ORDER[health] > _ORDER[self.health]:
            self.health = health
        self.reasons.append(reason)

    @property
    def reason(self) -> str:
        """All reasons, ``"; "``-joined (``""`` when tracking without remark)."""
        return "; ".join(self.reasons)


def classify(
    thresholds: HealthThresholds,
    n_points: int,
    quality: AlignmentQuality | None,
    imu_deviation: tuple[float, float] | None = None,
) -> HealthReport:
    """Health of one scan.

    Parameters
    ----------
    thresholds
        The bounds.
    n_points
        Points left after range filtering.
    quality
        Scan-to-map fit, or ``None`` when there was no map to register to.
    imu_deviation
        ``(translation m, rotation rad)`` between the registered pose and the IMU prediction,
        or ``None`` when no trustworthy IMU prediction exists.
    """
    t = thresholds
    report = HealthReport()
    if n_points < t.min_points:
        report.flag(Health.LOST, f"too few points in range ({n_points} < {t.min_points})")
        return report
    if quality is None:
        return report
    if (quality.n_correspondences < t.min_correspondences
            or quality.inlier_fraction < t.min_inlier_fraction):
        report.flag(
            Health.LOST,
            f"too few correspondences ({quality.n_correspondences} of {quality.n_source}; "
            f"need {t.min_correspondences} and {t.min_inlier_fraction:.0%})",
        )
        return report
    if quality.rms_m > t.max_rms_m:
        report.flag(Health.DEGRADED,
                    f"registration residual {quality.rms_m:.3f} m > {t.max_rms_m:.3f} m")
    if quality.translation_ratio < t.min_translation_ratio:
        d = np.round(quality.translation_weakest, 2).tolist()
        report.flag(
            Health.DEGRADED,
            f"degenerate geometry: translation along {d} unconstrained "
            f"(information ratio {quality.translation_ratio:.4f})",
        )
    if quality.rotation_ratio < t.min_rotation_ratio:
        report.flag(
            Health.DEGRADED,
            f"degenerate geometry: a rotation unconstrained "
            f"(information ratio {quality.rotation_ratio:.4f})",
        )
    if imu_deviation is not None:
        dp, dr = imu_deviation
        if dp > t.max_imu_translation_m or dr > t.max_imu_rotation_rad:
            report.flag(
                Health.DEGRADED,
                f"registration disagrees with the IMU prediction by {dp:.3f} m, "
                f"{np.degrees(dr):.1f} deg",
            )
    return report
