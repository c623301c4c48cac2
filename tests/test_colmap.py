"""COLMAP models: the text and binary formats against a reference reader written from
COLMAP's documentation, the change of frame to BAL, camera models, shared cameras, errors,
zip archives, and `python -m solver solve MODEL_DIR` end to end on Ladybug."""

from __future__ import annotations

import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import solver
from solver import colmap_format
from solver.camera import project
from solver.colmap import (
    read_model_zip,
    read_problem,
    read_problem_zip,
    solution_model,
    write_model_zip,
)
from solver.colmap_convert import (
    angle_axis_to_quaternion,
    apply_solution,
    bal_to_colmap,
    behind_camera,
    colmap_to_bal,
    quaternion_to_angle_axis,
)
from solver.colmap_format import (
    ColmapCamera,
    ColmapFormatError,
    ColmapImage,
    ColmapModel,
    ColmapPoint,
    model_bytes,
    read_model,
    write_model,
)
from solver.colmap_tracks import model_tracks

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
DUBROVNIK = DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"

# ---------------------------------------------------------------- reference reader
# Written from https://colmap.github.io/format.html alone (pycolmap is not a dependency):
# it shares no code with solver.colmap_format.

_NUM_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16}
_NAMES = ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE",
          "FULL_OPENCV", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
          "THIN_PRISM_FISHEYE", "RAD_TAN_THIN_PRISM_FISHEYE"]


def reference_read(folder: Path) -> tuple[dict, dict, dict]:
    """cameras {id: (model, w, h, params)}, images {id: (q, t, camera, name, [(x, y, pid)])},
    points {id: (xyz, rgb, error, [(image, idx)])}, from .bin if present, else .txt."""
    if (folder / "cameras.bin").exists():
        return _reference_binary(folder)
    lines = {k: [ln for ln in (folder / f"{k}.txt").read_text().split("\n")]
             for k in ("cameras", "images", "points3D")}
    cams = {}
    for ln in lines["cameras"]:
        if ln.strip() and not ln.startswith("#"):
            f = ln.split()
            cams[int(f[0])] = (f[1], int(f[2]), int(f[3]), [float(v) for v in f[4:]])
    images = {}
    body = [ln for ln in lines["images"] if not ln.startswith("#")]
    for head, kps in zip(body[0::2], body[1::2], strict=False):
        f, k = head.split(), kps.split()
        keypoints = [(float(k[i]), float(k[i + 1]), int(k[i + 2])) for i in range(0, len(k), 3)]
        images[int(f[0])] = ([float(v) for v in f[1:5]], [float(v) for v in f[5:8]],
                             int(f[8]), " ".join(f[9:]), keypoints)
    points = {}
    for ln in lines["points3D"]:
        if ln.strip() and not ln.startswith("#"):
            f = ln.split()
            points[int(f[0])] = ([float(v) for v in f[1:4]], [int(v) for v in f[4:7]],
                                 float(f[7]), [(int(f[i]), int(f[i + 1]))
                                               for i in range(8, len(f), 2)])
    return cams, images, points


def _reference_binary(folder: Path) -> tuple[dict, dict, dict]:
    def reader(name):
        data = (folder / name).read_bytes()
        pos = [0]

        def read(fmt):
            size = struct.calcsize("<" + fmt)
            out = struct.unpack_from("<" + fmt, data, pos[0])
            pos[0] += size
            return out
        return read, data, pos

    read, _, _ = reader("cameras.bin")
    cams = {}
    for _ in range(read("Q")[0]):
        cid, model, w, h = read("iiQQ")
        cams[cid] = (_NAMES[model], w, h, list(read("d" * _NUM_PARAMS[model])))
    read, data, pos = reader("images.bin")
    images = {}
    for _ in range(read("Q")[0]):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = read("idddddddi")
        end = data.index(b"\0", pos[0])
        name = data[pos[0]:end].decode()
        pos[0] = end + 1
        n = read("Q")[0]
        kps = [read("ddq") for _ in range(n)]
        images[iid] = ([qw, qx, qy, qz], [tx, ty, tz], cid, name, kps)
    read, _, _ = reader("points3D.bin")
    points = {}
    for _ in range(read("Q")[0]):
        pid, x, y, z, r, g, b, err = read("QdddBBBd")
        n = read("Q")[0]
        points[pid] = ([x, y, z], [r, g, b], err, [read("ii") for _ in range(n)])
    return cams, images, points


def reference_cost(folder: Path) -> float:
    """0.5 * sum of squared pixel residuals of a RADIAL-family model, from the spec's
    projection (R from the Hamilton quaternion, x = P/P.z, u = f (1 + k1 r^2 + k2 r^4) x + c)."""
    cams, images, points = reference_read(folder)
    total = 0.0
    for xyz, _, _, track in points.values():
        for image_id, idx in track:
            q, t, cid, _, kps = images[image_id]
            model, _, _, p = cams[cid]
            f, cx, cy = p[0], p[-2] if model == "PINHOLE" else p[1], p[-1] if model == \
                "PINHOLE" else p[2]
            k1 = p[3] if model in ("SIMPLE_RADIAL", "RADIAL") else 0.0
            k2 = p[4] if model == "RADIAL" else 0.0
            P = _qvec2rotmat(q) @ np.array(xyz) + np.array(t)
            x, y = P[0] / P[2], P[1] / P[2]
            d = 1 + k1 * (x * x + y * y) + k2 * (x * x + y * y) ** 2
            u, v = f * d * x + cx, f * d * y + cy
            total += 0.5 * ((u - kps[idx][0]) ** 2 + (v - kps[idx][1]) ** 2)
    return total


def _qvec2rotmat(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * w * z, 2 * z * x + 2 * w * y],
        [2 * x * y + 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * w * x],
        [2 * z * x - 2 * w * y, 2 * y * z + 2 * w * x, 1 - 2 * x * x - 2 * y * y]])


def bal_cost(problem: solver.BALProblem) -> float:
    return solver.solve(problem, solver.SolverOptions(max_iterations=0)).initial_cost


# ---------------------------------------------------------------- a hand-made model


def small_model() -> ColmapModel:
    """Non-contiguous ids, a shared camera, keypoints without a point, odd colours."""
    rng = np.random.default_rng(4)
    cameras = {
        7: ColmapCamera(7, "SIMPLE_RADIAL", 640, 480, np.array([500.0, 320.5, 240.25, -0.01])),
        3: ColmapCamera(3, "PINHOLE", 800, 600, np.array([610.0, 610.0, 401.0, 299.0])),
    }
    poses = [(np.array([0.99, 0.01, -0.1, 0.02]), np.array([0.1, -0.2, 0.3]), 7),
             (np.array([0.97, -0.05, 0.2, 0.01]), np.array([-0.4, 0.1, 0.2]), 7),
             (np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.5]), 3)]
    xyz = rng.normal(size=(5, 3)) * 0.5 + np.array([0, 0, 5.0])
    image_ids = [11, 5, 42]
    images, tracks = {}, {pid: [] for pid in (100, 2, 37, 8, 1000)}
    for (q, t, cid), iid in zip(poses, image_ids, strict=True):
        kps, ids = [], []
        for pid, X in zip(tracks, xyz, strict=True):
            P = _qvec2rotmat(q) @ X + t
            f, cx, cy = (cameras[cid].params[0], cameras[cid].params[-2 if cid == 3 else 1],
                         cameras[cid].params[-1 if cid == 3 else 2])
            kps.append([f * P[0] / P[2] + cx + rng.normal(), f * P[1] / P[2] + cy])
            ids.append(pid)
            tracks[pid].append((iid, len(kps) - 1))
            kps.append([1.5, 2.5])  # a keypoint that observes no point
            ids.append(-1)
        images[iid] = ColmapImage(iid, q, t, cid, f"dir/img {iid}.jpg", np.array(kps),
                                  np.array(ids, dtype=np.int64))
    points = {pid: ColmapPoint(pid, X, np.array([255, k * 40, 3], dtype=np.uint8), 0.5 + k,
                               np.array([i for i, _ in tracks[pid]]),
                               np.array([k for _, k in tracks[pid]]))
              for k, (pid, X) in enumerate(zip(tracks, xyz, strict=True))}
    return ColmapModel(cameras, images, points)


def assert_same_model(a: ColmapModel, b: ColmapModel) -> None:
    assert list(a.cameras) == list(b.cameras)
    for ca, cb in zip(a.cameras.values(), b.cameras.values(), strict=True):
        assert (ca.camera_id, ca.model, ca.width, ca.height) == (
            cb.camera_id, cb.model, cb.width, cb.height)
        assert np.array_equal(ca.params, cb.params)
    assert list(a.images) == list(b.images)
    for ia, ib in zip(a.images.values(), b.images.values(), strict=True):
        assert (ia.camera_id, ia.name) == (ib.camera_id, ib.name)
        for field in ("qvec", "tvec", "xys", "point3D_ids"):
            assert np.array_equal(getattr(ia, field), getattr(ib, field)), field
    assert list(a.points) == list(b.points)
    for pa, pb in zip(a.points.values(), b.points.values(), strict=True):
        assert pa.error == pb.error
        for field in ("xyz", "rgb", "image_ids", "point2D_idxs"):
            assert np.array_equal(getattr(pa, field), getattr(pb, field)), field


# ---------------------------------------------------------------- format


@pytest.mark.parametrize("fmt", ["text", "binary"])
def test_round_trip_is_exact_and_reads_in_the_reference_reader(tmp_path, fmt):
    model = small_model()
    write_model(model, tmp_path, fmt)
    again = read_model(tmp_path)
    assert again.format == fmt
    assert_same_model(model, again)
    assert model_bytes(again, fmt) == model_bytes(model, fmt)
    cams, images, points = reference_read(tmp_path)
    assert cams[7] == ("SIMPLE_RADIAL", 640, 480, [500.0, 320.5, 240.25, -0.01])
    q, t, cid, name, kps = images[5]
    assert (cid, name) == (7, "dir/img 5.jpg")
    assert [k[2] for k in kps] == [100, -1, 2, -1, 37, -1, 8, -1, 1000, -1]
    assert points[37][1] == [255, 80, 3] and points[37][3] == [(11, 4), (5, 4), (42, 4)]


def test_text_and_binary_convert_into_each_other(tmp_path):
    model = small_model()
    write_model(model, tmp_path / "bin", "binary")
    write_model(read_model(tmp_path / "bin"), tmp_path / "txt", "text")
    assert_same_model(model, read_model(tmp_path / "txt"))


def test_binary_wins_and_mixed_folders_are_refused(tmp_path):
    model = small_model()
    write_model(model, tmp_path, "binary")
    (tmp_path / "cameras.txt").write_text("# only a stray text file\n")
    assert read_model(tmp_path).format == "binary"
    with pytest.raises(ColmapFormatError, match="already holds cameras.bin"):
        write_model(model, tmp_path, "text")


@pytest.mark.parametrize(("file", "edit", "message"), [
    ("images.txt", lambda s: s.replace(" 7 dir/img 5.jpg", " 7"), r"images.txt line \d+: an "
     "image line must be 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', found 9"),
    ("cameras.txt", lambda s: s.replace("SIMPLE_RADIAL 640 480", "SIMPLE_RADIAL 640 4x0"),
     r"cameras.txt line 4: HEIGHT is not an integer: '4x0'"),
    ("cameras.txt", lambda s: s.replace("-0.01", ""), "SIMPLE_RADIAL has 4 parameters, found 3"),
    ("points3D.txt", lambda s: s.replace(" 11 4 ", " 11 5 ", 1),
     r"points3D.txt line \d+: the track of point 37 names keypoint 5 of image 11, whose "
     "POINT3D_ID is -1"),
    ("images.txt", lambda s: s.replace(" 3 dir/img 42.jpg", " 9 dir/img 42.jpg"),
     "image 42 names camera 9, which cameras.txt does not hold"),
    ("images.txt", lambda s: s.replace(" 1.5 2.5 -1 ", " 1.5 2.5 37 ", 1),
     r"images.txt line 6: keypoint 1 of image 11 names point 37, whose track in "
     "points3D.txt does not list it"),
    ("points3D.txt", lambda s: s.replace(" 11 4 5 4 ", " 11 4 11 4 ", 1),
     "the track of point 37 names keypoint 4 of image 11 twice"),
])
def test_text_errors_name_the_file_and_line(tmp_path, file, edit, message):
    write_model(small_model(), tmp_path, "text")
    path = tmp_path / file
    path.write_text(edit(path.read_text()))
    with pytest.raises(ColmapFormatError, match=message) as err:
        read_model(tmp_path)
    assert str(tmp_path / file) in str(err.value)


POINTS_TEXT = """# 3D point list
#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]

7 1.5 -2.25e-3 +3 255 0 +12 0.5 11 0 5 3
# a comment between points
\t8\t.5 1e2 -0 1 2 3 1.25 42 7
2305843009213693952 1 2 3 4 5 6 0.1 11 2 42 1
"""


def _same_points(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        p, q = a[k], b[k]
        assert (p.point3D_id, p.line, p.error) == (q.point3D_id, q.line, q.error)
        assert type(p.point3D_id) is int and type(p.error) is float
        for f in ("xyz", "rgb", "image_ids", "point2D_idxs"):
            x, y = getattr(p, f), getattr(q, f)
            assert x.dtype == y.dtype and np.array_equal(x, y), f


def test_points_text_all_at_once_equals_line_by_line():
    """points3D.txt converted in one pass gives exactly the line-by-line reading: comments
    and blank lines between points, tabs, signs, exponents; a POINT3D_ID past 2^53 (not
    exact in a double) sends the whole file to the line-by-line reading, which keeps it."""
    lines = POINTS_TEXT.splitlines()
    assert colmap_format._points_columns(lines) is None  # the id 2^61
    small = lines[:-1]
    fast = colmap_format._points_columns(small)
    assert fast is not None and [p.line for p in fast.values()] == [4, 6]
    _same_points(fast, colmap_format._points_text_lines(small))
    assert fast[8].xyz.tolist() == [0.5, 100.0, 0.0] and fast[7].rgb.tolist() == [255, 0, 12]
    whole = colmap_format._points_text(POINTS_TEXT.encode())
    assert list(whole) == [7, 8, 2**61]
    model = small_model()
    data = model_bytes(model, "text")["points3D"]
    _same_points(colmap_format._points_columns(data.decode().splitlines()),
                 colmap_format._points_text_lines(data.decode().splitlines()))


@pytest.mark.parametrize(("line", "message"), [
    ("7 1 2 3 255 0 12 0.5 11 0.0", r"line 1: a track entry is not an integer: '0\.0'"),
    ("7.0 1 2 3 255 0 12 0.5 11 0", r"line 1: POINT3D_ID is not an integer: '7\.0'"),
    ("7 0x1 2 3 255 0 12 0.5 11 0", r"line 1: a coordinate is not a number: '0x1'"),
    ("7 1 2 3 256 0 12 0.5 11 0", r"line 1: a colour 256 is out of range \[0, 255\]"),
    ("7 1 2 3 255 0 12 0.5 11", r"line 1: a point line must be .* found 9 field\(s\)"),
    ("7 1 2 3 255 0 12 nan 11 2147483648", r"line 1: a track entry 2147483648 is out of range"),
    ("7 1 2 3 255 0 12 0.5 11 0\n7 1 2 3 4 5 6 0.5 5 0", r"line 2: POINT3D_ID 7 appears twice"),
])
def test_points_text_errors_are_the_line_by_line_ones(line, message):
    lines = line.split("\n")
    assert colmap_format._points_columns(lines) is None
    with pytest.raises(ColmapFormatError, match=message):
        colmap_format._points_text(line.encode())


def test_keypoint_lines_all_at_once_equal_line_by_line(monkeypatch):
    data = model_bytes(small_model(), "text")["images"]
    fast = colmap_format._images_text(data)
    monkeypatch.setattr(colmap_format, "_keypoints", lambda line: None)
    slow = colmap_format._images_text(data)
    assert list(fast) == list(slow) == [11, 5, 42]
    for k in fast:
        a, b = fast[k], slow[k]
        assert (a.name, a.line, a.camera_id) == (b.name, b.line, b.camera_id)
        for f in ("qvec", "tvec", "xys", "point3D_ids"):
            assert getattr(a, f).dtype == getattr(b, f).dtype
            assert np.array_equal(getattr(a, f), getattr(b, f)), f


@pytest.mark.parametrize(("keypoints", "message"), [
    ("1.5 2.5 0.5", r"line 2: POINT3D_ID is not an integer: '0\.5'"),
    ("1.5 2.5 -2", r"line 2: POINT3D_ID -2 is out of range"),
    ("1.5 2.5 -1 3", r"line 2: the keypoint line of an image must be 'X Y POINT3D_ID' "
     r"repeated, found 4 fields"),
    ("1.5 x -1", r"line 2: a keypoint coordinate is not a number: 'x'"),
])
def test_keypoint_line_errors_are_the_line_by_line_ones(keypoints, message):
    assert colmap_format._keypoints(keypoints) is None
    data = f"11 1 0 0 0 0 0 0 7 a.jpg\n{keypoints}\n".encode()
    with pytest.raises(ColmapFormatError, match=message):
        colmap_format._images_text(data)


def test_binary_errors(tmp_path):
    write_model(small_model(), tmp_path, "binary")
    images = tmp_path / "images.bin"
    data = images.read_bytes()
    images.write_bytes(data[:-5])
    with pytest.raises(ColmapFormatError, match="images.bin: the file ends inside image 2"):
        read_model(tmp_path)
    images.write_bytes(data + b"\0")
    with pytest.raises(ColmapFormatError, match="1 bytes follow the last record"):
        read_model(tmp_path)
    (tmp_path / "points3D.bin").unlink()
    images.unlink()
    with pytest.raises(ColmapFormatError, match="it holds only cameras.bin"):
        read_model(tmp_path)


# ---------------------------------------------------------------- frame change


def test_frame_change_gives_colmaps_residuals():
    """BAL residuals of the converted problem are COLMAP's pixel residuals (du, -dv)."""
    model = small_model()
    model.cameras[3] = ColmapCamera(3, "RADIAL", 800, 600,
                                    np.array([610.0, 401.0, 299.0, 0.02, -0.003]))
    problem, mapping = colmap_to_bal(model)
    predicted = project(problem.cameras, problem.points, problem.camera_index,
                        problem.point_index)
    bal = predicted - problem.observations
    for k, (image_id, idx) in enumerate(mapping.keypoints.tolist()):
        im = model.images[image_id]
        cam = model.cameras[im.camera_id]
        f, cx, cy = cam.params[0], cam.params[1], cam.params[2]
        k1 = cam.params[3]
        k2 = cam.params[4] if cam.model == "RADIAL" else 0.0
        P = _qvec2rotmat(im.qvec) @ model.points[int(mapping.point_ids[problem.point_index[k]])
                                                 ].xyz + im.tvec
        x, y = P[:2] / P[2]
        r2 = x * x + y * y
        d = 1 + k1 * r2 + k2 * r2 * r2
        du, dv = f * d * x + cx - im.xys[idx, 0], f * d * y + cy - im.xys[idx, 1]
        assert bal[k] == pytest.approx([du, -dv], rel=1e-12, abs=1e-9)
    assert not behind_camera(problem).any()


def test_quaternion_conversions_invert_each_other():
    rng = np.random.default_rng(0)
    w = np.vstack([rng.normal(size=(200, 3)), [[0, 0, 0], [1e-20, 0, 0], [np.pi - 1e-9, 0, 0]]])
    q = angle_axis_to_quaternion(w)
    assert np.allclose(np.linalg.norm(q, axis=1), 1, rtol=0, atol=1e-15)
    small = np.linalg.norm(w, axis=1) < np.pi
    back = quaternion_to_angle_axis(q)
    assert np.allclose(back[small], w[small], rtol=1e-14, atol=1e-300)
    assert np.allclose(quaternion_to_angle_axis(-3 * q), back, rtol=1e-14, atol=1e-300)


@pytest.mark.parametrize("path", [DUBROVNIK, LADYBUG])
@pytest.mark.parametrize("fmt", ["text", "binary"])
def test_bal_to_colmap_to_bal_is_lossless(tmp_path, path, fmt):
    problem = solver.read_bal(path)
    write_model(bal_to_colmap(problem), tmp_path, fmt)
    again, _ = read_problem(tmp_path)
    for name in ("points", "observations", "camera_index", "point_index"):
        assert np.array_equal(getattr(again, name), getattr(problem, name)), name
    assert np.array_equal(again.cameras[:, 3:], problem.cameras[:, 3:])
    ulp = np.spacing(np.abs(problem.cameras[:, :3]))
    assert np.all(np.abs(again.cameras[:, :3] - problem.cameras[:, :3]) <= 8 * ulp)
    assert bal_cost(again) == pytest.approx(bal_cost(problem), rel=1e-13)
    assert reference_cost(tmp_path) == pytest.approx(bal_cost(problem), rel=1e-9)


def test_points_behind_a_camera_round_trip_and_are_flagged(tmp_path):
    problem = solver.read_bal(DUBROVNIK)
    point = problem.point_index[0]
    camera = problem.camera_index[0]
    R = solver.camera.rotation_matrices(problem.cameras[camera, :3])[0]
    q_point = R @ problem.points[point] + problem.cameras[camera, 3:6]
    # Mirror the point through the camera centre: it now lies behind camera `camera`.
    behind = R.T @ (-q_point - problem.cameras[camera, 3:6])
    points = problem.points.copy()
    points[point] = behind
    moved = problem.with_solution(problem.cameras, points)
    flags = behind_camera(moved)
    assert flags[0] and flags.sum() >= 1
    write_model(bal_to_colmap(moved), tmp_path, "text")
    again, _ = read_problem(tmp_path)
    assert np.array_equal(again.points, moved.points)
    assert np.array_equal(behind_camera(again), flags)
    assert bal_cost(again) == pytest.approx(bal_cost(moved), rel=1e-13)


# ---------------------------------------------------------------- camera models


def _one_camera_model(model: str, params: list[float]) -> ColmapModel:
    base = small_model()
    base.cameras = {7: ColmapCamera(7, model, 640, 480, np.array(params)), 3: base.cameras[3]}
    return base


@pytest.mark.parametrize(("model", "params", "bal"), [
    ("SIMPLE_PINHOLE", [500.0, 320.0, 240.0], [500.0, 0.0, 0.0]),
    ("PINHOLE", [500.0, 500.0, 320.0, 240.0], [500.0, 0.0, 0.0]),
    ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, -0.01], [500.0, -0.01, 0.0]),
    ("RADIAL", [500.0, 320.0, 240.0, -0.01, 0.002], [500.0, -0.01, 0.002]),
])
def test_camera_models_map_onto_f_k1_k2(model, params, bal):
    problem, mapping = colmap_to_bal(_one_camera_model(model, params))
    assert problem.cameras[0, 6:].tolist() == bal
    assert mapping.principal_points[0].tolist() == [320.0, 240.0]
    # Unchanged intrinsics write back the camera as it was.
    out = apply_solution(mapping, problem.cameras, problem.points)
    assert out.cameras[7].model == model and out.cameras[7].params.tolist() == params


@pytest.mark.parametrize(("model", "params", "match"), [
    ("PINHOLE", [500.0, 501.0, 320.0, 240.0], "PINHOLE with fx 500.0 != fy 501.0"),
    ("OPENCV", [500.0, 500.0, 320.0, 240.0, 0.1, 0.0, 0.0, 0.0],
     "camera 7 has camera model OPENCV, which Faisceau cannot refine"),
])
def test_unsupported_cameras_are_clear_errors(tmp_path, model, params, match):
    write_model(_one_camera_model(model, params), tmp_path, "text")
    with pytest.raises(ColmapFormatError, match=match) as err:
        read_problem(tmp_path)
    assert str(err.value).startswith(f"{tmp_path / 'cameras.txt'} line 4:")


def test_refined_distortion_upgrades_the_model():
    problem, mapping = colmap_to_bal(_one_camera_model("SIMPLE_PINHOLE", [500.0, 320.0, 240.0]))
    cameras = problem.cameras.copy()
    cameras[:2, 7] = 0.01  # k1 for both images of camera 7, alike
    out = apply_solution(mapping, cameras, problem.points)
    assert out.cameras[7].model == "SIMPLE_RADIAL"
    assert out.cameras[7].params.tolist() == [500.0, 320.0, 240.0, 0.01]
    cameras[:2, 8] = -0.001
    out = apply_solution(mapping, cameras, problem.points)
    assert out.cameras[7].model == "RADIAL"
    assert out.cameras[7].params.tolist() == [500.0, 320.0, 240.0, 0.01, -0.001]


def test_shared_camera_stays_shared_or_splits_explicitly(tmp_path):
    model = small_model()
    problem, mapping = colmap_to_bal(model)
    cameras = problem.cameras.copy()
    cameras[:2, 6] = 505.0  # images 11 and 5 (camera 7) refined alike
    out = apply_solution(mapping, cameras, problem.points)
    assert list(out.cameras) == [7, 3] and out.cameras[7].params[0] == 505.0
    assert out.images[11].camera_id == out.images[5].camera_id == 7 and not out.comments

    cameras[1, 6] = 506.0  # now apart: camera 7 splits, image 11 (first) keeps its id
    out = apply_solution(mapping, cameras, problem.points)
    assert list(out.cameras) == [7, 8, 3]
    assert out.images[11].camera_id == 7 and out.images[5].camera_id == 8
    assert out.cameras[8].params.tolist() == [506.0, 320.5, 240.25, -0.01]
    write_model(out, tmp_path, "text")
    text = (tmp_path / "cameras.txt").read_text()
    assert ("# camera 7 was shared by images 11, 5; their intrinsics were refined apart, so "
            "they are now cameras 7, 8") in text
    again, _ = read_problem(tmp_path)
    assert np.array_equal(again.cameras[:, 6:], cameras[:, 6:])


def test_model_tracks_gather_each_observation_in_track_order():
    model = small_model()
    model.points[37].image_ids = model.points[37].image_ids[::-1].copy()  # not image order
    model.points[37].point2D_idxs = model.points[37].point2D_idxs[::-1].copy()
    tracks = model_tracks(model)
    images, points = list(model.images.values()), list(model.points.values())
    expected = [(j, list(model.images).index(i), i, k, images[list(model.images).index(i)].xys[k])
                for j, p in enumerate(points)
                for i, k in zip(p.image_ids.tolist(), p.point2D_idxs.tolist(), strict=True)]
    assert tracks.point_index.tolist() == [e[0] for e in expected]
    assert tracks.image_index.tolist() == [e[1] for e in expected]
    assert tracks.image_ids.tolist() == [e[2] for e in expected]
    assert tracks.point2D_idxs.tolist() == [e[3] for e in expected]
    assert np.array_equal(tracks.xys, np.array([e[4] for e in expected]))


@pytest.mark.parametrize("image_id, idx, message", [
    (11, 10, "the track of point 37 names keypoint 10 of image 11, which has 10 keypoints"),
    (11, -1, "the track of point 37 names keypoint -1 of image 11, which has 10 keypoints"),
    (6, 0, "the track of point 37 names image 6, which images.txt does not hold"),
])
def test_model_tracks_refuse_a_track_the_model_lacks(image_id, idx, message):
    model = small_model()
    model.points[37].image_ids[0], model.points[37].point2D_idxs[0] = image_id, idx
    with pytest.raises(ColmapFormatError, match=message):
        model_tracks(model)
    with pytest.raises(ColmapFormatError, match=message):
        colmap_to_bal(model)


def test_write_back_keeps_what_the_solve_did_not_change():
    model = small_model()
    model.images[5].qvec = model.images[5].qvec * 2.0  # COLMAP normalizes; we keep the bits
    problem, mapping = colmap_to_bal(model)
    cameras, points = problem.cameras.copy(), problem.points.copy()
    cameras[0, 3] += 0.01  # moves image 11 only
    points[1, 0] += 0.1
    out = apply_solution(mapping, cameras, points)
    assert np.array_equal(out.images[5].qvec, model.images[5].qvec)
    assert np.array_equal(out.images[42].tvec, model.images[42].tvec)
    assert out.images[11].tvec[0] == pytest.approx(model.images[11].tvec[0] + 0.01)
    assert np.array_equal(out.points[100].xyz, model.points[100].xyz)
    assert out.points[2].xyz[0] == model.points[2].xyz[0] + 0.1
    for pid, p in out.points.items():
        assert np.array_equal(p.point2D_idxs, model.points[pid].point2D_idxs)
        assert np.array_equal(p.rgb, model.points[pid].rgb)
        assert p.error >= 0 and p.error != model.points[pid].error
    assert [im.name for im in out.images.values()] == [im.name for im in model.images.values()]


# ---------------------------------------------------------------- zip


def test_zip_round_trip_in_a_folder():
    model = small_model()
    for fmt in ("text", "binary"):
        data = write_model_zip(model, fmt, folder="sparse/0")
        with zipfile.ZipFile(__import__("io").BytesIO(data)) as z:
            assert sorted(z.namelist()) == sorted(
                f"sparse/0/{k}.{'txt' if fmt == 'text' else 'bin'}"
                for k in ("cameras", "images", "points3D"))
        again = read_model_zip(data)
        assert again.format == fmt
        assert_same_model(model, again)


def test_zip_of_a_solution_maps_back_to_its_problem(tmp_path):
    from solver.export import colmap_zip_bytes

    model = small_model()
    problem, mapping = colmap_to_bal(model)
    cameras = problem.cameras.copy()
    cameras[:, 3] += 0.01
    data = colmap_zip_bytes(problem, cameras, problem.points, "colmap-bin", mapping)
    (tmp_path / "m.zip").write_bytes(data)
    again, again_mapping = read_problem_zip(tmp_path / "m.zip")
    assert again_mapping.model.format == "binary"
    assert np.allclose(again.cameras, cameras, rtol=1e-15, atol=1e-15)
    assert list(again_mapping.image_ids) == [11, 5, 42]
    assert bal_cost(again) == pytest.approx(bal_cost(problem.with_solution(
        cameras, problem.points)), rel=1e-13)
    dubrovnik = solver.read_bal(DUBROVNIK)
    fresh, _ = read_problem_zip(colmap_zip_bytes(dubrovnik, dubrovnik.cameras,
                                                 dubrovnik.points))
    assert np.array_equal(fresh.observations, dubrovnik.observations)
    with pytest.raises(ValueError, match="unknown COLMAP format 'ply'"):
        colmap_zip_bytes(problem, cameras, problem.points, "ply")
    with pytest.raises(ColmapFormatError, match="the archive:cameras.txt line 4: camera 7 "
                       "has camera model OPENCV"):
        read_problem_zip(write_model_zip(_one_camera_model(
            "OPENCV", [500.0, 500.0, 320.0, 240.0, 0.1, 0.0, 0.0, 0.0])))


def test_zip_errors(tmp_path):
    with pytest.raises(ColmapFormatError, match="not a readable .zip archive"):
        read_model_zip(b"not a zip")
    buffer = __import__("io").BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        z.writestr("sparse/cameras.txt", "")
    with pytest.raises(ColmapFormatError, match="holds no COLMAP model.*sparse/cameras.txt"):
        read_model_zip(buffer.getvalue())
    model = small_model()
    two = tmp_path / "two.zip"
    with zipfile.ZipFile(two, "w") as z:
        for folder in ("a", "b"):
            for kind, data in model_bytes(model, "text").items():
                z.writestr(f"{folder}/{kind}.txt", data)
    with pytest.raises(ColmapFormatError, match="holds 2 COLMAP models, in 'a'/, 'b'/"):
        read_model_zip(two)
    with pytest.raises(ColmapFormatError, match="more than the limit of 100"):
        read_model_zip(write_model_zip(model), max_bytes=100)
    bad = model_bytes(model, "text")
    bad["images"] = bad["images"].replace(b" 7 dir/img 5.jpg", b" 7")
    buffer = __import__("io").BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        for kind, data in bad.items():
            z.writestr(f"m/{kind}.txt", data)
    with pytest.raises(ColmapFormatError, match=r"the archive:m/images.txt line \d+"):
        read_model_zip(buffer.getvalue())


# ---------------------------------------------------------------- CLI on Ladybug


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "solver", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(("fmt", "flag"), [("text", "colmap-text"), ("binary", "colmap-bin")])
def test_cli_solves_a_ladybug_model_to_the_bal_cost(tmp_path, fmt, flag):
    problem = solver.read_bal(LADYBUG)
    write_model(bal_to_colmap(problem), tmp_path / "model", fmt)
    done = run_cli("solve", str(tmp_path / "model"), "--out", str(tmp_path / "out"),
                   "--out-format", flag)
    assert done.returncode == 0, done.stderr
    suffix = ".txt" if fmt == "text" else ".bin"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        f"cameras{suffix}", f"images{suffix}", f"points3D{suffix}"]
    cams, images, points = reference_read(tmp_path / "out")
    assert len(cams) == 49 and len(images) == 49 and len(points) == 7776
    refined, _ = read_problem(tmp_path / "out")
    direct = solver.solve(problem)
    assert bal_cost(refined) == pytest.approx(direct.final_cost, rel=1e-9)
    assert reference_cost(tmp_path / "out") == pytest.approx(direct.final_cost, rel=1e-9)


def test_cli_errors_exit_2_with_file_and_line(tmp_path):
    write_model(small_model(), tmp_path, "text")
    path = tmp_path / "points3D.txt"
    path.write_text(path.read_text().replace(" 255 0 3 ", " 255 0 x "))
    done = run_cli("solve", str(tmp_path))
    assert done.returncode == 2
    assert done.stderr.startswith(f"error: {path} line 4: a colour is not an integer: 'x'")
    assert "Traceback" not in done.stderr
    path.unlink()
    done = run_cli("info", str(tmp_path))
    assert done.returncode == 2 and "a COLMAP model needs cameras, images and points3D" in \
        done.stderr


def test_cli_writes_a_bal_input_as_a_model_and_warns_on_points_behind(tmp_path):
    done = run_cli("solve", str(DUBROVNIK), "--max-iterations", "3", "--out",
                   str(tmp_path / "m"), "--out-format", "colmap-text")
    assert done.returncode == 0, done.stderr
    refined, _ = read_problem(tmp_path / "m")
    direct = solver.solve(solver.read_bal(DUBROVNIK), solver.SolverOptions(max_iterations=3))
    assert bal_cost(refined) == pytest.approx(direct.final_cost, rel=1e-9)

    problem = solver.read_bal(DUBROVNIK)
    points = problem.points.copy()
    points[problem.point_index[0]] *= -50.0
    write_model(solution_model(problem, problem.cameras, points), tmp_path / "behind")
    done = run_cli("solve", str(tmp_path / "behind"), "--max-iterations", "1")
    assert done.returncode == 0, done.stderr
    assert "have their point behind the camera" in done.stderr


def test_binary_points_errors(tmp_path):
    """points3D.bin read at once: truncation inside a track, a count larger than its
    records, a repeated id and trailing bytes are each named."""
    model = small_model()
    write_model(model, tmp_path, "binary")
    path = tmp_path / "points3D.bin"
    data = path.read_bytes()
    last = len(model.points) - 1
    cases = [
        (data[:-3], rf"points3D.bin: the file ends inside point {last} \(byte \d+\)"),
        (struct.pack("<Q", len(model.points) + 1) + data[8:],
         rf"the file ends inside point {last + 1} \(byte {len(data)}\)"),
        (struct.pack("<Q", 2 ** 62) + data[8:], r"the file ends inside point \d+"),
        (data + b"\0", "1 bytes follow the last record"),
    ]
    first_id = next(iter(model.points))
    second_at = 8 + 51 + 8 * len(model.points[first_id].image_ids)
    cases.append((data[:second_at] + struct.pack("<Q", first_id) + data[second_at + 8:],
                  f"points3D.bin: POINT3D_ID {first_id} appears twice"))
    for content, message in cases:
        path.write_bytes(content)
        with pytest.raises(ColmapFormatError, match=message):
            read_model(tmp_path)
    path.write_bytes(data)
    again = read_model(tmp_path)
    for point_id, point in model.points.items():
        read = again.points[point_id]
        np.testing.assert_array_equal(read.xyz, point.xyz)
        np.testing.assert_array_equal(read.rgb, point.rgb)
        assert read.error == point.error
        np.testing.assert_array_equal(read.image_ids, point.image_ids)
        np.testing.assert_array_equal(read.point2D_idxs, point.point2D_idxs)
