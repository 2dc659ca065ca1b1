"""Bin pose from the ArUco marker on the bin wall in an RGB image (paper Section III-B), with OpenCV.

What a real cell runs on the environment camera (host side, NumPy): detect the marker with
`cv2.aruco.ArucoDetector`, estimate its pose with `cv2.solvePnP` (SOLVEPNP_IPPE_SQUARE, object points of
FACTS.md), and turn it into the bin pose in the robot base frame,

    T_base_bin = T_base_camera  T_camera_marker  T_bin_marker^-1,

from the camera extrinsics and the marker's known place on the bin (`bins.T_bin_marker`). The controller
uses the planar part (x, y, yaw) for the Kalman filter (dbpf_jax.predict) and places the bin's five cuboids at
the estimate. The batched simulator uses a calibrated observation model of this detector instead
(dbpf_jax.sensors.marker_observe).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dbpf_jax import bins


@dataclasses.dataclass(frozen=True)
class MarkerDetection:
    """Result of one image.

    Attributes:
        found: the bin's marker (id and dictionary of dbpf_jax.bins) was detected and its pose solved.
        T_camera_marker: (4, 4) marker pose in the camera's optical frame (NaN if not found).
        T_base_bin: (4, 4) bin pose in the robot base frame (NaN if not found).
        pose: (4,) planar bin pose (x, y, z, yaw) in the base frame (NaN if not found).
        reprojection_error: RMS corner reprojection error (px), NaN if not found.
        reason: "" when found, else why not ("not detected", "pose failed").
    """

    found: bool
    T_camera_marker: np.ndarray
    T_base_bin: np.ndarray
    pose: np.ndarray
    reprojection_error: float
    reason: str = ""


def _nan_result(reason: str) -> MarkerDetection:
    nan = np.full((4, 4), np.nan)
    return MarkerDetection(False, nan, nan.copy(), np.full(4, np.nan), float("nan"), reason)


def marker_object_points(size: float = bins.MARKER_SIZE) -> np.ndarray:
    """(4, 3) corners in the marker frame, in ArUco's order (clockwise from top-left), as IPPE_SQUARE wants."""
    L = size / 2
    return np.array([[-L, L, 0], [L, L, 0], [L, -L, 0], [-L, -L, 0]], np.float64)


def planar_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, z, yaw) (4,) of a pose (4, 4); yaw = heading of its x axis about z."""
    return np.array([T[0, 3], T[1, 3], T[2, 3], np.arctan2(T[1, 0], T[0, 0])])


def bin_from_marker(T_base_camera: np.ndarray, T_camera_marker: np.ndarray, bin_size,
                    upright: bool = True) -> np.ndarray:
    """T_base_bin (4, 4) = T_base_camera T_camera_marker T_bin_marker^-1.

    With `upright`, the bin is known to stand level (on a conveyor parallel to the base's xy plane): its
    rotation becomes the yaw-only rotation nearest to the estimate, about the marker centre. A marker's
    tilt is the least certain part of a single-marker pose, and the bin origin lies ~0.1-0.2 m from the
    marker, so a tilt error of 1 deg would otherwise move it by 2-3 mm.
    """
    T_bin_marker = bins.T_bin_marker(bin_size)
    T_base_marker = np.asarray(T_base_camera) @ np.asarray(T_camera_marker)
    T = T_base_marker @ np.linalg.inv(T_bin_marker)
    if upright:
        yaw = np.arctan2(T[1, 0], T[0, 0])
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = T_base_marker[:3, 3] - R @ T_bin_marker[:3, 3]
    return T


class MarkerDetector:
    """ArUco detection + IPPE pose of the bin marker, built once and called per image.

    Args:
        K: (3, 3) camera matrix in OpenCV's convention (pixel centres at integer coordinates).
        T_base_camera: (4, 4) camera optical frame (z forward, x right, y down) in the robot base frame.
        bin_size: "small" | "middle" | "large" or (l, w, h) in metres.
        dist_coeffs: lens distortion (OpenCV order) or None for none.
        marker_id, dictionary, marker_size: the marker; defaults from dbpf_jax.bins.
        upright: the bin stands level (see `bin_from_marker`).
    """

    def __init__(self, K, T_base_camera, bin_size, dist_coeffs=None, marker_id: int = bins.MARKER_ID,
                 dictionary: str = bins.MARKER_DICT, marker_size: float = bins.MARKER_SIZE, upright: bool = True):
        import cv2

        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K must be a finite 3x3 camera matrix with fx, fy > 0, got {K!r}")
        T = np.asarray(T_base_camera, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_base_camera must be a finite 4x4 pose, got shape {T.shape}")
        if not hasattr(cv2.aruco, dictionary):
            raise ValueError(f"dictionary must name a cv2.aruco predefined dictionary (e.g. 'DICT_4X4_50'), "
                             f"got {dictionary!r}")
        self.K, self.T_base_camera, self.bin_size = K, T, bins.resolve_bin(bin_size)
        self.dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, np.float64)
        self.marker_id, self.marker_size, self.upright = int(marker_id), float(marker_size), bool(upright)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
                                                 params)
        self._obj = marker_object_points(self.marker_size)

    def __call__(self, image: np.ndarray) -> MarkerDetection:
        """Detect the bin marker in an RGB (H, W, 3) or grey (H, W) uint8 image."""
        import cv2

        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
            raise ValueError(f"image must be uint8 (H, W) grey or (H, W, 3|4) RGB(A), got {img.dtype} {img.shape}")
        grey = img if img.ndim == 2 else cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None or self.marker_id not in ids.ravel():
            return _nan_result("not detected")
        c = np.asarray(corners[list(ids.ravel()).index(self.marker_id)], np.float64).reshape(4, 2)
        ok, rvec, tvec = cv2.solvePnP(self._obj, c, self.K, self.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok or not np.all(np.isfinite(tvec)):
            return _nan_result("pose failed")
        proj, _ = cv2.projectPoints(self._obj, rvec, tvec, self.K, self.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - c) ** 2, 1))))
        T_cm = np.eye(4)
        T_cm[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cm[:3, 3] = tvec.ravel()
        T_bb = bin_from_marker(self.T_base_camera, T_cm, self.bin_size, self.upright)
        return MarkerDetection(True, T_cm, T_bb, planar_pose(T_bb), err)
