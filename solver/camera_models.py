"""COLMAP's camera models: projection of points in the camera frame and its analytic Jacobian.

Each model maps a point P = (X, Y, Z) in the camera frame (COLMAP's convention: the camera
looks down +z, y down the image) to pixels, as COLMAP's ``ImgFromCam`` does
(src/colmap/sensor/models): ``x = X / Z``, ``y = Y / Z``, then the model's distortion
``(x, y) -> (x + dx, y + dy)``, then ``u = fx (x + dx) + cx``, ``v = fy (y + dy) + cy``.

| model | parameters | distortion (r2 = x^2 + y^2) |
| --- | --- | --- |
| SIMPLE_PINHOLE | f, cx, cy | none |
| PINHOLE | fx, fy, cx, cy | none |
| SIMPLE_RADIAL | f, cx, cy, k | dx = x k r2 |
| RADIAL | f, cx, cy, k1, k2 | dx = x (k1 r2 + k2 r2^2) |
| OPENCV | fx, fy, cx, cy, k1, k2, p1, p2 | RADIAL's, plus tangential terms (below) |

OPENCV: ``dx = x (k1 r2 + k2 r2^2) + 2 p1 x y + p2 (r2 + 2 x^2)`` and
``dy = y (k1 r2 + k2 r2^2) + 2 p2 x y + p1 (r2 + 2 y^2)``.

One-focal models use f for fx and fy. COLMAP refuses to project a point with Z below
machine epsilon (its cost function then gives a zero residual); these functions project it
anyway, as the BAL camera does (docs/colmap.md, "Points behind a camera"). Everything is
vectorized over observations: the parameters come gathered per observation (n x k).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import SolverError

__all__ = ["CAMERA_MODELS", "CameraModel", "camera_model", "project", "project_jacobian"]

# (x, y, extra (n x e)) -> (dx, dy, d(x+dx, y+dy)/d(x, y) (n x 2 x 2), d/d extra (n x 2 x e))
Distortion = Callable[[np.ndarray, np.ndarray, np.ndarray],
                      tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def _no_distortion(x: np.ndarray, y: np.ndarray, extra: np.ndarray):
    n = len(x)
    eye = np.zeros((n, 2, 2), dtype=x.dtype)
    eye[:, 0, 0] = eye[:, 1, 1] = 1
    return np.zeros_like(x), np.zeros_like(y), eye, np.zeros((n, 2, 0), dtype=x.dtype)


def _radial(x: np.ndarray, y: np.ndarray, k1: np.ndarray, k2: np.ndarray):
    """Radial terms: (radial, g = d radial / d r2, r2) with radial = k1 r2 + k2 r2^2."""
    r2 = x * x + y * y
    return k1 * r2 + k2 * r2 * r2, k1 + 2 * k2 * r2, r2


def _radial_jacobian(x, y, radial, g):
    j = np.empty((len(x), 2, 2), dtype=x.dtype)
    xy = 2 * g * x * y
    j[:, 0, 0] = 1 + radial + 2 * g * x * x
    j[:, 0, 1] = j[:, 1, 0] = xy
    j[:, 1, 1] = 1 + radial + 2 * g * y * y
    return j


def _simple_radial(x: np.ndarray, y: np.ndarray, extra: np.ndarray):
    k = extra[:, 0]
    radial, g, r2 = _radial(x, y, k, np.zeros_like(k))
    je = np.empty((len(x), 2, 1), dtype=x.dtype)
    je[:, 0, 0], je[:, 1, 0] = x * r2, y * r2
    return x * radial, y * radial, _radial_jacobian(x, y, radial, g), je


def _two_radial(x: np.ndarray, y: np.ndarray, extra: np.ndarray):
    radial, g, r2 = _radial(x, y, extra[:, 0], extra[:, 1])
    je = np.empty((len(x), 2, 2), dtype=x.dtype)
    je[:, 0, 0], je[:, 1, 0] = x * r2, y * r2
    je[:, 0, 1], je[:, 1, 1] = x * r2 * r2, y * r2 * r2
    return x * radial, y * radial, _radial_jacobian(x, y, radial, g), je


def _opencv(x: np.ndarray, y: np.ndarray, extra: np.ndarray):
    p1, p2 = extra[:, 2], extra[:, 3]
    radial, g, r2 = _radial(x, y, extra[:, 0], extra[:, 1])
    xy = x * y
    dx = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    dy = y * radial + 2 * p2 * xy + p1 * (r2 + 2 * y * y)
    j = _radial_jacobian(x, y, radial, g)
    j[:, 0, 0] += 2 * p1 * y + 6 * p2 * x
    j[:, 0, 1] += 2 * p1 * x + 2 * p2 * y
    j[:, 1, 0] += 2 * p2 * y + 2 * p1 * x
    j[:, 1, 1] += 2 * p2 * x + 6 * p1 * y
    je = np.empty((len(x), 2, 4), dtype=x.dtype)
    je[:, 0, 0], je[:, 1, 0] = x * r2, y * r2
    je[:, 0, 1], je[:, 1, 1] = x * r2 * r2, y * r2 * r2
    je[:, 0, 2], je[:, 1, 2] = 2 * xy, r2 + 2 * y * y
    je[:, 0, 3], je[:, 1, 3] = r2 + 2 * x * x, 2 * xy
    return dx, dy, j, je


@dataclass(frozen=True)
class CameraModel:
    """One camera model: its COLMAP name and id, parameter names, which parameters are
    focal lengths, principal point and extra (distortion) ones, and its distortion."""

    name: str
    model_id: int
    param_names: tuple[str, ...]
    focal: tuple[int, ...]
    principal: tuple[int, int]
    extra: tuple[int, ...]
    distortion: Distortion

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    def check(self, params: np.ndarray) -> np.ndarray:
        """`params` as float64 of this model's length, or a SolverError saying what it needs."""
        p = np.asarray(params, dtype=np.float64).ravel()
        if p.size != self.num_params:
            raise SolverError(f"camera model {self.name} takes {self.num_params} parameters "
                              f"({', '.join(self.param_names)}), not {p.size}")
        return p


CAMERA_MODELS: dict[str, CameraModel] = {m.name: m for m in (
    CameraModel("SIMPLE_PINHOLE", 0, ("f", "cx", "cy"), (0,), (1, 2), (), _no_distortion),
    CameraModel("PINHOLE", 1, ("fx", "fy", "cx", "cy"), (0, 1), (2, 3), (), _no_distortion),
    CameraModel("SIMPLE_RADIAL", 2, ("f", "cx", "cy", "k"), (0,), (1, 2), (3,),
                _simple_radial),
    CameraModel("RADIAL", 3, ("f", "cx", "cy", "k1", "k2"), (0,), (1, 2), (3, 4),
                _two_radial),
    CameraModel("OPENCV", 4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), (0, 1),
                (2, 3), (4, 5, 6, 7), _opencv),
)}


def camera_model(name: str) -> CameraModel:
    """The model called `name`, or a SolverError listing the models Faisceau refines."""
    model = CAMERA_MODELS.get(str(name).upper())
    if model is None:
        raise SolverError(f"camera model {name} is not supported: Faisceau refines "
                          f"{', '.join(CAMERA_MODELS)}")
    return model


def _parts(model: CameraModel, params: np.ndarray, points: np.ndarray):
    params = np.asarray(params)
    pc = np.asarray(points)
    iz = 1 / pc[:, 2]
    x, y = pc[:, 0] * iz, pc[:, 1] * iz
    dx, dy, jd, je = model.distortion(x, y, params[:, list(model.extra)])
    fx = params[:, model.focal[0]]
    fy = params[:, model.focal[-1]]
    xd, yd = x + dx, y + dy
    uv = np.empty((len(pc), 2), dtype=np.result_type(params, pc))
    uv[:, 0] = fx * xd + params[:, model.principal[0]]
    uv[:, 1] = fy * yd + params[:, model.principal[1]]
    return uv, (iz, x, y, xd, yd, fx, fy, jd, je)


def project(model: CameraModel, params: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixels (n x 2) of points in the camera frame (n x 3), parameters per point (n x k)."""
    return _parts(model, params, points)[0]


def project_jacobian(model: CameraModel, params: np.ndarray, points: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixels n x 2, d pixels / d point n x 2 x 3, d pixels / d params n x 2 x k)."""
    uv, (iz, x, y, xd, yd, fx, fy, jd, je) = _parts(model, params, points)
    n = len(uv)
    # d(x, y)/dP = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]; d uv / dP = diag(fx, fy) jd dxy/dP.
    a = jd * np.stack([fx, fy], axis=1)[:, :, None]
    j_point = np.empty((n, 2, 3), dtype=uv.dtype)
    j_point[:, :, 0] = a[:, :, 0] * iz[:, None]
    j_point[:, :, 1] = a[:, :, 1] * iz[:, None]
    j_point[:, :, 2] = -(a[:, :, 0] * x[:, None] + a[:, :, 1] * y[:, None]) * iz[:, None]
    j_params = np.zeros((n, 2, model.num_params), dtype=uv.dtype)
    if len(model.focal) == 1:
        j_params[:, 0, model.focal[0]] = xd
        j_params[:, 1, model.focal[0]] = yd
    else:
        j_params[:, 0, model.focal[0]] = xd
        j_params[:, 1, model.focal[1]] = yd
    j_params[:, 0, model.principal[0]] = 1
    j_params[:, 1, model.principal[1]] = 1
    if model.extra:
        j_params[:, 0, list(model.extra)] = fx[:, None] * je[:, 0, :]
        j_params[:, 1, list(model.extra)] = fy[:, None] * je[:, 1, :]
    return uv, j_point, j_params
