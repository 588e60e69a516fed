"""Robot coordinates: the camera's lens model and the image-to-robot-plane homography.

Two calibrations, each a JSON file:

* :class:`CameraModel` (``fgam calibrate-camera``): the lens (camera matrix and distortion
  coefficients) from chessboard images, OpenCV's ``calibrateCamera``.
* :class:`Calibration` (``fgam calibrate``): the homography from image pixels to the robot's
  work plane in mm, fitted on "N-point" pairs (the robot touches marks the camera sees). With
  a camera model, pixels are undistorted before the homography, at fitting time and in
  :meth:`Calibration.to_robot`, so a library user gets the numbers the server gives.

>>> calib = Calibration.load("station-a.json")              # doctest: +SKIP
>>> calib.to_robot([(612.4, 388.1), (701.0, 390.2)])         # doctest: +SKIP
array([[152.31, 48.02], [170.12, 48.44]])
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgam._atomic import atomic_write_text
from fgam.errors import FgamError
from fgam.imageio import read_image
from fgam.types import is_finite_number, is_real_number

__all__ = [
    "CalibrationError",
    "CameraModel",
    "Calibration",
    "PairResidual",
    "read_pairs",
    "fit_calibration",
    "calibrate_camera",
    "find_board",
]

CALIBRATION_FORMAT = "fgam-calibration"
CAMERA_FORMAT = "fgam-camera"
#: The version of both files this fgam writes and reads.
FILE_VERSION = 1
_IMAGE_SUFFIXES = {".bmp", ".png", ".tif", ".tiff", ".jpg", ".jpeg"}
# Below this ratio of singular values a point set spans no plane (it lies on a line).
_COLLINEAR_RATIO = 1e-3
# The homography's denominator w = H[2] . (x, y, 1) must keep one sign over the pairs, at
# least this share of its largest magnitude there (w ~ 1 / depth: a depth ratio of 1000);
# to_robot returns NaN where it is smaller or of the other sign (at or beyond the horizon).
_HORIZON_RATIO = 1e-3
#: Fewest pairs a RANSAC fit (more than 4 pairs) must keep: one more than any 4 fit exactly.
MIN_RANSAC_INLIERS = 5
#: Most inner corners along either side of a calibration board.
MAX_BOARD_CORNERS = 100


class CalibrationError(FgamError, ValueError):
    """Calibration input that cannot give a trustworthy calibration (one line, the reason)."""


def _clip(text: str, limit: int = 60) -> str:
    """`text` cut to `limit` characters (an ellipsis where cut), for an error message."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _points(points: Any, what: str = "points") -> np.ndarray:
    """`points` as an ``(n, 2)`` float64 array.

    One ``(x, y)`` gives ``(1, 2)``, an empty sequence ``(0, 2)``. An int or float array is
    taken as it is (the hot path of :meth:`Calibration.to_robot`); anything else goes
    through :func:`_real_array`, which refuses text, bools, complex numbers and objects.

    Raises
    ------
    CalibrationError
        Naming `what`: not ``(x, y)`` pairs of real numbers, or a non-finite coordinate.
    """
    if isinstance(points, np.ndarray) and points.dtype.kind in "fiu":
        arr = points.astype(np.float64, copy=False)
    else:
        arr = _real_array(points, what)
    if arr.ndim == 1 and arr.size in (0, 2):
        arr = arr.reshape(-1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise CalibrationError(f"{what} must be an (n, 2) array of (x, y), got shape {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        i = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise CalibrationError(f"{what} must be finite numbers, got {arr[i].tolist()} at index {i}")
    return arr


def _real_array(points: Any, what: str) -> np.ndarray:
    """`points`, anything but an int or float array, as a float64 array of its numbers.

    NumPy would read ``"1"`` and ``True`` as 1.0 and fail on the rest with a bare
    ValueError or TypeError; here all that is a :class:`CalibrationError` naming `what`.
    """
    must = f"{what} must be an (n, 2) array of (x, y) numbers"
    if isinstance(points, (str, bytes)):
        raise CalibrationError(f"{must}, got text {_clip(repr(points))}")
    try:
        arr = np.asarray(points)
    except ValueError:  # NumPy's error for a ragged sequence
        raise CalibrationError(
            f"{must}, got points of different lengths: {_clip(repr(points))}"
        ) from None
    except TypeError as exc:
        raise CalibrationError(f"{must}, got {type(points).__name__}: {exc}") from None
    kind = arr.dtype.kind
    if kind in "fiu":
        return arr.astype(np.float64)
    if kind == "O":
        bads = [v for v in arr.flat if not is_real_number(v)]
        if not bads:  # Python numbers NumPy keeps as objects (an int too big for int64)
            try:
                return arr.astype(np.float64)
            except (OverflowError, TypeError, ValueError):
                raise CalibrationError(
                    f"{what} must be finite numbers, got one too large for a float"
                ) from None
        bad = bads[0]
        if hasattr(bad, "x") and hasattr(bad, "y"):  # fgam.Point, say
            raise CalibrationError(
                f"{must}, got a {type(bad).__name__}: pass its (x, y), e.g. "
                "[(p.x, p.y) for p in points]"
            )
        got = f"{_clip(repr(bad))} (a {type(bad).__name__})"
    else:
        got = {"b": "bools", "c": "complex numbers", "S": "bytes", "U": "text"}.get(
            kind, f"values of dtype {arr.dtype}"
        )
        got = f"{got}: {_clip(repr(points))}"
    raise CalibrationError(f"{must}, got {got}")


@dataclass(frozen=True)
class CameraModel:
    """A lens model: pinhole camera matrix and OpenCV distortion coefficients.

    Attributes
    ----------
    camera_matrix : ndarray
        ``(3, 3)`` float64 ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist_coeffs : ndarray
        ``(n,)`` float64, OpenCV order ``k1, k2, p1, p2, k3, ...``.
    image_size : (int, int)
        ``(height, width)`` of the images it was fitted on.
    rms_px : float
        RMS reprojection error of the chessboard corners, in pixels.
    images_used : tuple of str
        The images on which the board was found.
    images_without_board : tuple of str
        The images on which it was not.
    """

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    image_size: tuple[int, int]
    rms_px: float = float("nan")
    images_used: tuple[str, ...] = ()
    images_without_board: tuple[str, ...] = ()

    def undistort(self, points: Any) -> np.ndarray:
        """Pixel points of the distorted image -> pixel points of an ideal pinhole camera.

        Parameters
        ----------
        points : array-like, (n, 2)
            ``(x, y)`` pixels as the camera sees them (OpenCV convention).

        Returns
        -------
        ndarray
            ``(n, 2)`` float64, the same points with the lens distortion removed, in the
            pixels of the same camera matrix.
        """
        pts = _points(points)
        if not len(pts):
            return pts.copy()
        # Iterated to convergence (OpenCV's default stops after 5 steps).
        out = cv2.undistortPoints(
            pts.reshape(-1, 1, 2),
            self.camera_matrix,
            self.dist_coeffs,
            P=self.camera_matrix,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10),
        )
        return out.reshape(-1, 2).astype(np.float64)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible form (what :meth:`save` writes)."""
        return {
            "format": CAMERA_FORMAT,
            "version": FILE_VERSION,
            "camera_matrix": self.camera_matrix.tolist(),
            "dist_coeffs": self.dist_coeffs.tolist(),
            "image_size": list(self.image_size),
            "rms_px": self.rms_px,
            "images_used": list(self.images_used),
            "images_without_board": list(self.images_without_board),
        }

    @classmethod
    def from_dict(cls, d: Any, source: str = "camera model") -> CameraModel:
        """Build from :meth:`to_dict`'s form; :class:`CalibrationError` if malformed."""
        with _reading(source, CAMERA_FORMAT, d, "camera file"):
            k = np.asarray(d["camera_matrix"], dtype=np.float64)
            dist = np.asarray(d["dist_coeffs"], dtype=np.float64).ravel()
            h, w = (int(v) for v in d["image_size"])
            rms = float(d.get("rms_px", float("nan")))
            used = tuple(str(v) for v in d.get("images_used", ()))
            without = tuple(str(v) for v in d.get("images_without_board", ()))
        if k.shape != (3, 3) or not np.isfinite(k).all() or dist.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{source} has a malformed camera matrix or coefficients")
        if not np.isfinite(dist).all():
            raise CalibrationError(f"{source} has non-finite distortion coefficients")
        fx, fy = k[0, 0], k[1, 1]
        if not (fx > 0 and fy > 0) or k[2].tolist() != [0.0, 0.0, 1.0] or k[1, 0] != 0:
            raise CalibrationError(
                f"{source}: the camera matrix is not one of a camera (focal lengths "
                f"{fx!r} and {fy!r} must be positive, its last row 0 0 1)"
            )
        if h < 1 or w < 1:
            raise CalibrationError(f"{source} has an image size of {h}x{w}")
        return cls(k, dist, (h, w), rms, used, without)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the model as JSON, atomically."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> CameraModel:
        """Read a file written by :meth:`save` (or ``fgam calibrate-camera``)."""
        return cls.from_dict(_read_json(path), f"camera file {str(path)!r}")


@dataclass(frozen=True)
class PairResidual:
    """One calibration pair and how well the fitted homography maps it.

    ``error_mm`` is the distance between the pair's robot point and the image point mapped
    through the homography; ``inlier`` is False for a pair RANSAC rejected.
    """

    pixel: tuple[float, float]
    robot: tuple[float, float]
    error_mm: float
    inlier: bool


@dataclass(frozen=True)
class Calibration:
    """Image pixels -> robot work-plane millimetres, for one camera pose (one station).

    Attributes
    ----------
    homography : ndarray
        ``(3, 3)`` float64 from (undistorted, when `camera` is set) pixels to mm.
    camera : CameraModel or None
        The lens model applied before the homography.
    residuals : tuple of PairResidual
        The pairs it was fitted on and their errors.
    rms_mm : float
        RMS of the inliers' errors in mm.
    """

    homography: np.ndarray
    camera: CameraModel | None = None
    residuals: tuple[PairResidual, ...] = field(default=())
    rms_mm: float = float("nan")
    # The sign of the homography's denominator w at the inlier pairs and the least |w| a
    # point must have to be mapped (from the pairs; without them, the sign at pixel 0, 0).
    _w_sign: float = field(default=1.0, init=False, repr=False, compare=False)
    _w_floor: float = field(default=0.0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        w = _denominators(self.homography, self._inlier_points())
        if not len(w):  # no pairs (a file written by hand): the sign at the image's corner
            w = _denominators(self.homography, np.zeros((1, 2)))
            if np.isfinite(w).all() and w[0] != 0:
                object.__setattr__(self, "_w_sign", float(np.sign(w[0])))
        elif np.isfinite(w).all() and np.abs(w).max() > 0:
            big = w[np.argmax(np.abs(w))]
            object.__setattr__(self, "_w_sign", float(np.sign(big)))
            object.__setattr__(self, "_w_floor", float(_HORIZON_RATIO * abs(big)))

    def _inlier_points(self) -> np.ndarray:
        """The inlier pairs' pixels as the homography takes them (undistorted)."""
        pts = np.array([r.pixel for r in self.residuals if r.inlier], np.float64).reshape(-1, 2)
        if self.camera is not None and len(pts):
            pts = self.camera.undistort(pts)
        return pts

    def to_robot(self, points: Any) -> np.ndarray:
        """Map pixel points ``(x, y)`` (OpenCV convention) to robot-plane ``(X, Y)`` in mm.

        Parameters
        ----------
        points : array-like, (n, 2) or (2,)
            An int or float array, or a sequence of ``(x, y)`` pairs of real numbers (one
            ``(x, y)`` is one point). An empty sequence gives an empty ``(0, 2)`` result,
            so ``to_robot([(p.x, p.y) for p in result.points])`` holds for 0 points too.

        Returns
        -------
        ndarray
            ``(n, 2)`` float64 millimetres. A point the homography cannot map to the work
            plane gives ``(nan, nan)``: one on or beyond the image's horizon (the line the
            homography sends to infinity), where its denominator is ~0 or of the other sign
            than at the calibration's pairs (no robot point; never a silent ``(0, 0)``).
            NaN comes out only for such finite pixels; a NaN pixel raises.

        Raises
        ------
        CalibrationError
            `points` not of shape ``(n, 2)`` or ``(2,)``; a value that is not a real number
            (text, a bool, a complex number, None, an object such as :class:`fgam.Point`:
            pass its ``(p.x, p.y)``); points of different lengths; a NaN or infinite
            coordinate.
        """
        pts = _points(points)
        if not len(pts):
            return pts.copy()
        if self.camera is not None:
            pts = self.camera.undistort(pts)
        out = _apply_homography(self.homography, pts)
        unseen = self._w_sign * _denominators(self.homography, pts) <= self._w_floor
        if unseen.any():  # OpenCV gives (0, 0) where w ~ 0, and a point past the horizon
            out[unseen] = np.nan
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible form (what :meth:`save` writes)."""
        return {
            "format": CALIBRATION_FORMAT,
            "version": FILE_VERSION,
            "homography": self.homography.tolist(),
            "camera": None if self.camera is None else self.camera.to_dict(),
            "rms_mm": self.rms_mm,
            "pairs": [
                {
                    "pixel": list(r.pixel),
                    "robot_mm": list(r.robot),
                    "error_mm": r.error_mm,
                    "inlier": r.inlier,
                }
                for r in self.residuals
            ],
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the calibration as JSON, atomically."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> Calibration:
        """Read a file written by :meth:`save` (or ``fgam calibrate``).

        Raises
        ------
        CalibrationError
            A missing, non-JSON or malformed file (naming a malformed pair: its pixel
            or robot point not 2 finite numbers, say), or one whose pairs are crossed or
            lie on one line but one.
        """
        source = f"calibration file {str(path)!r}"
        d = _read_json(path)
        with _reading(source, CALIBRATION_FORMAT, d, "calibration"):
            h = np.asarray(d["homography"], dtype=np.float64)
            camera = d.get("camera")
            pairs = d.get("pairs", [])
            if not isinstance(pairs, list):
                raise CalibrationError(f"{source}: pairs must be a list, got {_json(pairs)}")
            residuals = tuple(_pair(p, i, source) for i, p in enumerate(pairs, start=1))
            rms = float(d.get("rms_mm", float("nan")))
        if h.shape != (3, 3) or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-300:
            raise CalibrationError(f"{source} has a malformed homography")
        cam = None if camera is None else CameraModel.from_dict(camera, source)
        calib = cls(h, cam, residuals, rms)
        if _crosses_horizon(h, calib._inlier_points()):
            raise CalibrationError(f"{source}: {_CROSSED}; calibrate again")
        inliers = [r for r in residuals if r.inlier]
        for name, pts in (
            ("pixel", np.array([r.pixel for r in inliers], np.float64).reshape(-1, 2)),
            ("robot", np.array([r.robot for r in inliers], np.float64).reshape(-1, 2)),
        ):
            if len(pts) >= 4 and _all_but_one_collinear(pts):
                raise CalibrationError(
                    f"{source}: {_on_one_line(len(pts), f'{name} points of its pairs')}: "
                    f"{_NO_THREE}; calibrate again"
                )
        return calib


def _json(value: Any) -> str:
    """`value` (read from JSON) as the file writes it, clipped for an error message."""
    return _clip(json.dumps(value))


def _pair(p: Any, i: int, source: str) -> PairResidual:
    """Pair `i` (counted from 1) of a calibration file's ``pairs``.

    Raises
    ------
    CalibrationError
        Naming `source` and the pair: not an object; its ``pixel`` or ``robot_mm`` not 2
        finite numbers (bools are not numbers); ``error_mm`` not a number; ``inlier`` not
        true or false.
    """
    if not isinstance(p, dict):
        raise CalibrationError(f"{source}: pair {i} must be an object, got {_json(p)}")
    for key in ("pixel", "robot_mm", "error_mm", "inlier"):
        if key not in p:
            raise CalibrationError(f"{source}: pair {i} has no {key!r}")
    for key in ("pixel", "robot_mm"):
        v = p[key]
        if not (isinstance(v, list) and len(v) == 2 and all(map(is_finite_number, v))):
            raise CalibrationError(
                f"{source}: pair {i}: {key} must be 2 finite numbers, got {_json(v)}"
            )
    # error_mm is only reported, so a non-finite one (json's NaN) is kept as it is.
    if not is_real_number(p["error_mm"]):
        raise CalibrationError(
            f"{source}: pair {i}: error_mm must be a number, got {_json(p['error_mm'])}"
        )
    if not isinstance(p["inlier"], bool):
        raise CalibrationError(
            f"{source}: pair {i}: inlier must be true or false, got {_json(p['inlier'])}"
        )
    pixel, robot = p["pixel"], p["robot_mm"]
    return PairResidual(
        (float(pixel[0]), float(pixel[1])),
        (float(robot[0]), float(robot[1])),
        float(p["error_mm"]),
        p["inlier"],
    )


def _read_text(path: str | os.PathLike, what: str = "", encoding: str = "utf-8") -> str:
    """The text of a file; :class:`CalibrationError` naming `what` and the path if it is
    missing or unreadable."""
    name = f"{what} {str(path)!r}" if what else repr(str(path))
    try:
        return Path(path).read_text(encoding=encoding)
    except FileNotFoundError:
        raise CalibrationError(f"{name} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{name} cannot be read: {exc}") from None


def _read_json(path: str | os.PathLike) -> Any:
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{str(path)!r} is not JSON: {exc}") from None
    except RecursionError:
        raise CalibrationError(f"{str(path)!r} is not an fgam file: nested too deeply") from None


@contextmanager
def _reading(source: str, fmt: str, d: Any, kind: str) -> Iterator[None]:
    """Check that `d` (from `source`) is an fgam file of format `fmt`, and turn a missing
    key or a value of the wrong type met in the block into one :class:`CalibrationError`."""
    try:
        if d.get("format") != fmt:
            raise CalibrationError(f"{source} is not an fgam {kind} (format)")
        version = d.get("version", FILE_VERSION)
        if type(version) is not int or version != FILE_VERSION:
            raise CalibrationError(
                f"{source} is of version {version!r}; this fgam reads version {FILE_VERSION}"
            )
        yield
    except CalibrationError:
        raise
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{source} is malformed: {exc}") from None


def _apply_homography(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(pts.reshape(-1, 1, 2), h).reshape(-1, 2).astype(np.float64)


def _denominators(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """The homography's denominators ``w = H[2] . (x, y, 1)`` at `pts`."""
    return pts @ h[2, :2] + h[2, 2]


_CROSSED = (
    "the pairs are crossed (a robot point swapped with another?): their homography puts "
    "the horizon between the marks, so no camera sees them in this order"
)


def _crosses_horizon(h: np.ndarray, pts: np.ndarray) -> bool:
    """True where the denominator w of `h` does not keep one sign over `pts`, by a margin
    of _HORIZON_RATIO of its largest magnitude: the line `h` sends to infinity (the
    horizon) then crosses their convex hull, which a camera looking at a plane never
    gives (w is linear in x, y: one sign at the points is one sign over their hull)."""
    if not len(pts):
        return False
    w = _denominators(h, pts)
    big = float(np.abs(w).max())
    if not (np.isfinite(w).all() and big > 0):
        return True
    return bool(w.min() <= _HORIZON_RATIO * big and w.max() >= -_HORIZON_RATIO * big)


def read_pairs(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read calibration pairs from a CSV file: ``x, y, X, Y`` per line.

    ``x, y`` are image pixels, ``X, Y`` robot-plane mm. A first line none of whose fields
    is a number is taken as a header; blank lines and lines starting with ``#`` are
    skipped.

    Returns
    -------
    (pixels, robot) : two (n, 2) float64 arrays

    Raises
    ------
    CalibrationError
        A missing file, a file without pairs, a line without four fields, or a field that
        is not a finite number (naming the line).
    """
    p = Path(path)
    text = _read_text(p, "pairs file", encoding="utf-8-sig")
    rows: list[list[float]] = []
    first = True
    lines = csv.reader(io.StringIO(text))
    try:
        numbered = list(enumerate(lines, start=1))
    except csv.Error as exc:
        raise CalibrationError(f"{p.name} line {lines.line_num}: not CSV: {exc}") from None
    for lineno, fields in numbered:
        fields = [f.strip() for f in fields]
        if not any(fields) or fields[0].startswith("#"):
            continue
        values = []
        for f in fields:
            try:
                v = float(f)
            except ValueError:
                v = None
            values.append(v)
        if first and all(v is None for v in values):
            first = False
            continue  # a header line
        first = False
        if len(fields) != 4:
            raise CalibrationError(
                f"{p.name} line {lineno}: expected 4 fields x, y, X, Y, got {len(fields)}"
            )
        bad = [f for f, v in zip(fields, values, strict=True) if v is None or not math.isfinite(v)]
        if bad:
            raise CalibrationError(f"{p.name} line {lineno}: {bad[0]!r} is not a finite number")
        rows.append([float(v) for v in values])
    if not rows:
        what = "only a header line" if not first else "only blank or comment lines"
        raise CalibrationError(f"{p.name} holds no x, y, X, Y pairs ({what})")
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    return arr[:, :2].copy(), arr[:, 2:].copy()


def _spans_plane(pts: np.ndarray) -> bool:
    centred = pts - pts.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[0] > 0 and s[-1] / s[0] > _COLLINEAR_RATIO)


def _all_but_one_collinear(pts: np.ndarray) -> bool:
    """True where one line holds all of the n >= 4 points but (at most) one.

    A homography needs 4 points with no three on a line; n >= 4 points hold such 4 unless
    a line holds n - 1 of them (for 4 points: three on a line). Points are "on a line"
    where their RMS distance from their own best line is under _COLLINEAR_RATIO of the
    RMS spread of all the points along their main axis.
    """
    n = len(pts)
    if n < 4:
        return False
    spread = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)[0] / math.sqrt(n)
    if not spread > 0:
        return True
    for i in range(n):
        rest = np.delete(pts, i, axis=0)
        thin = np.linalg.svd(rest - rest.mean(axis=0), compute_uv=False)[-1]
        if thin / math.sqrt(n - 1) < _COLLINEAR_RATIO * spread:
            return True
    return False


def _on_one_line(n: int, what: str) -> str:
    """'k of the n <what> are collinear', for n points of which a line holds k = n - 1."""
    return f"{'three' if n == 4 else n - 1} of the {n} {what} are collinear"


_NO_THREE = "a homography needs 4 points, no three on a line"


def _check_pairs(pixels: np.ndarray, robot: np.ndarray) -> None:
    if len(pixels) != len(robot):
        raise CalibrationError(f"{len(pixels)} pixel points but {len(robot)} robot points")
    n = len(pixels)
    if n < 4:
        raise CalibrationError(f"{n} pair(s) given; a homography needs at least 4")
    for name, pts in (("pixel", pixels), ("robot", robot)):
        _, first, counts = np.unique(pts, axis=0, return_index=True, return_counts=True)
        if (counts > 1).any():
            dup = pts[first[counts > 1][0]]
            raise CalibrationError(
                f"duplicated {name} point ({dup[0]:g}, {dup[1]:g}): each pair must be a "
                "different mark"
            )
        if not _spans_plane(pts):
            raise CalibrationError(f"the {name} points are collinear: they must span the plane")
        if _all_but_one_collinear(pts):
            raise CalibrationError(f"{_on_one_line(n, f'{name} points')}: {_NO_THREE}")


def fit_calibration(
    pixels: Any,
    robot: Any,
    camera: CameraModel | None = None,
    ransac_mm: float = 1.0,
) -> Calibration:
    """Fit the image-to-robot-plane homography on N-point pairs.

    Parameters
    ----------
    pixels : array-like, (n, 2)
        Image points ``(x, y)`` of the marks, as the camera sees them.
    robot : array-like, (n, 2)
        The robot-plane points ``(X, Y)`` in mm of the same marks.
    camera : CameraModel, optional
        Lens model: the pixels are undistorted before the fit (a file: pass
        ``CameraModel.load(path)``).
    ransac_mm : float
        RANSAC inlier threshold in mm (a finite number > 0), used when there are more
        than 4 pairs.

    Returns
    -------
    Calibration
        With the error of every pair and the inliers' RMS in mm.

    Raises
    ------
    CalibrationError
        A `camera` that is not a CameraModel or a `ransac_mm` that is not a number > 0
        (naming the argument); points that are not ``(x, y)`` pairs of finite numbers;
        fewer than 4 pairs, duplicated points, collinear points (a line holding all of the
        pairs, or the RANSAC inliers, but one), a degenerate fit, or crossed pairs (a fit
        whose horizon, the line it maps to infinity, runs between the pairs).
    """
    if camera is not None and not isinstance(camera, CameraModel):
        hint = (
            " (load a file with CameraModel.load)" if isinstance(camera, (str, os.PathLike)) else ""
        )
        raise CalibrationError(
            f"camera must be a CameraModel or None, got {type(camera).__name__} "
            f"{_clip(repr(camera))}{hint}"
        )
    if not (is_finite_number(ransac_mm) and ransac_mm > 0):
        raise CalibrationError(
            f"ransac_mm, the RANSAC threshold, must be a number > 0 mm, got {ransac_mm!r}"
        )
    px = _points(pixels, "pixel points")
    mm = _points(robot, "robot points")
    _check_pairs(px, mm)
    src = camera.undistort(px) if camera is not None else px
    if len(px) > 4:
        h, mask = cv2.findHomography(
            src, mm, cv2.RANSAC, ransac_mm, maxIters=5000, confidence=0.999
        )
    else:
        h, mask = cv2.findHomography(src, mm, 0)
    if h is None or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-300:
        raise CalibrationError("the pairs give no homography (degenerate configuration)")
    inlier = mask.ravel().astype(bool) if mask is not None else np.ones(len(px), bool)
    # Any 4 pairs fit a homography exactly, so a RANSAC fit proves something only where
    # more agree with it: at least MIN_RANSAC_INLIERS, and more than half of the pairs.
    n_in = int(inlier.sum())
    if len(px) > 4 and (n_in < MIN_RANSAC_INLIERS or 2 * n_in <= len(px)):
        raise CalibrationError(
            f"only {n_in} of {len(px)} pairs agree within {ransac_mm} mm (a fit needs at "
            f"least {MIN_RANSAC_INLIERS}, and more than half); check the pairs or raise the "
            "RANSAC threshold"
        )
    if not _spans_plane(mm[inlier]):
        raise CalibrationError(
            f"the {n_in} pairs that agree within {ransac_mm} mm are collinear; check the pairs"
        )
    for name, pts in (("pixel", px), ("robot", mm)):
        if _all_but_one_collinear(pts[inlier]):
            agree = f"pairs that agree within {ransac_mm} mm"
            raise CalibrationError(
                f"{_on_one_line(n_in, agree)} ({name} points): {_NO_THREE}; check the pairs"
            )
    if _crosses_horizon(h, src[inlier]):
        raise CalibrationError(_CROSSED)
    err = np.hypot(*(_apply_homography(h, src) - mm).T)
    residuals = tuple(
        PairResidual(
            (float(px[i, 0]), float(px[i, 1])),
            (float(mm[i, 0]), float(mm[i, 1])),
            float(err[i]),
            bool(inlier[i]),
        )
        for i in range(len(px))
    )
    rms = float(np.sqrt(np.mean(err[inlier] ** 2)))
    return Calibration(h / h[2, 2], camera, residuals, rms)


def _parse_board(board: str | Sequence[int]) -> tuple[int, int]:
    if isinstance(board, str):
        parts = board.lower().split("x")
        try:
            cols, rows = (int(v) for v in parts)
        except ValueError:
            raise CalibrationError(
                f"board {board!r} must be COLSxROWS of inner corners, e.g. 9x6"
            ) from None
    else:
        cols, rows = (int(v) for v in board)
    if cols < 2 or rows < 2:
        raise CalibrationError(f"the board needs at least 2x2 inner corners, got {cols}x{rows}")
    if max(cols, rows) > MAX_BOARD_CORNERS:
        raise CalibrationError(
            f"a board of {cols}x{rows} inner corners: at most {MAX_BOARD_CORNERS} a side"
        )
    return cols, rows


def find_board(gray: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """The chessboard's inner corners in `gray` to sub-pixel precision, or None if not found.

    Parameters
    ----------
    gray : ndarray
        2-D uint8 image.
    board : (cols, rows)
        Inner corners per row and per column.

    Returns
    -------
    ndarray or None
        ``(cols * rows, 2)`` float32 ``(x, y)`` in OpenCV's order.
    """
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, board, flags=flags)
    if not found:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (7, 7), (-1, -1), crit)
    return corners.reshape(-1, 2)


def calibrate_camera(
    images: str | os.PathLike | Sequence[str | os.PathLike],
    board: str | Sequence[int],
    square_mm: float,
) -> CameraModel:
    """Fit a lens model on chessboard images (``findChessboardCorners``, ``calibrateCamera``).

    Parameters
    ----------
    images : folder or sequence of paths
        The images (a folder: every BMP, PNG, TIFF or JPEG file in it, sorted by name).
    board : "COLSxROWS" or (cols, rows)
        Inner corners of the chessboard, e.g. ``"9x6"``.
    square_mm : float
        Side of one square in mm (sets the scale of the board's pose, not the lens model).

    Returns
    -------
    CameraModel
        With the RMS reprojection error in px and the images on which no board was found.

    Raises
    ------
    CalibrationError
        A `square_mm` that is not a number > 0, no images, images of different sizes, or
        fewer than 3 with the board found.
    """
    cols, rows = _parse_board(board)
    if not (is_finite_number(square_mm) and square_mm > 0):
        raise CalibrationError(
            f"square_mm, the square size, must be a number > 0 mm, got {square_mm!r}"
        )
    if isinstance(images, (str, os.PathLike)):
        folder = Path(images)
        if not folder.is_dir():
            what = "is not a folder" if folder.exists() else "does not exist"
            raise CalibrationError(f"image folder {str(folder)!r} {what}")
        paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    else:
        paths = [Path(p) for p in images]
    if not paths:
        raise CalibrationError("no BMP, PNG, TIFF or JPEG images to calibrate on")
    obj = np.zeros((rows * cols, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * float(square_mm)
    size: tuple[int, int] | None = None
    object_points, image_points, used, missing = [], [], [], []
    for p in paths:
        gray = read_image(p)
        if size is None:
            size = gray.shape
        elif gray.shape != size:
            raise CalibrationError(
                f"{p.name} is {gray.shape[1]}x{gray.shape[0]} px, the others "
                f"{size[1]}x{size[0]}: one camera, one size"
            )
        corners = find_board(gray, (cols, rows))
        if corners is None:
            missing.append(p.name)
            continue
        object_points.append(obj)
        image_points.append(corners.reshape(-1, 1, 2).astype(np.float32))
        used.append(p.name)
    if len(used) < 3:
        raise CalibrationError(
            f"the {cols}x{rows} board was found on {len(used)} of {len(paths)} image(s); "
            "at least 3 are needed"
        )
    assert size is not None
    rms, k, dist, _, _ = cv2.calibrateCamera(
        object_points, image_points, (size[1], size[0]), None, None
    )
    return CameraModel(
        np.asarray(k, np.float64),
        np.asarray(dist, np.float64).ravel(),
        (int(size[0]), int(size[1])),
        float(rms),
        tuple(used),
        tuple(missing),
    )
