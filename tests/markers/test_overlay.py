"""Patient-model overlay: mesh loaders, exact projection, silhouette-only changes, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.markers.aruco import render_marker_image
from opticnav.markers.overlay import (
    Mesh,
    OverlayStyle,
    box_mesh,
    draw_overlay,
    load_mesh,
    load_registration,
    place_model,
    project_mesh,
    silhouette_mask,
    write_ply,
)
from opticnav.markers.tracking import marker_model_mm

SIZE = (480, 360)


def camera(dist=(0.0, 0, 0, 0, 0), name="left", cam_from_world=None) -> Camera:
    K = np.array([[700.0, 0, 240], [0, 700, 180], [0, 0, 1]])
    return Camera(name, *SIZE, K, np.array(dist), cam_from_world or Rigid3())


def marker_pose() -> Rigid3:
    """world_from_marker: facing the camera (z out of the face towards it), tilted."""
    flip = Rigid3.from_rodrigues(np.array([np.pi, 0, 0]), np.zeros(3)).R
    tilt = Rigid3.from_rodrigues(np.array([0.3, -0.25, 0.1]), np.zeros(3)).R
    return Rigid3(flip @ tilt, np.array([5.0, -3.0, 300.0]))


MARKER_FROM_MODEL = Rigid3.from_rodrigues(np.array([0.0, 0.0, 0.4]), np.array([0.0, 0.0, 10.0]))


def triangle_set(mesh: Mesh) -> set:
    """Triangles as sets of vertex coordinates (independent of vertex order / numbering)."""
    return {frozenset(tuple(np.round(mesh.vertices_mm[i], 9)) for i in f) for f in mesh.faces}


# -- loaders -----------------------------------------------------------------------------

def write_obj(path: Path, mesh: Mesh) -> None:
    """OBJ of box_mesh's six quads, with v/vt, v//vn and negative-index face records."""
    f = mesh.faces  # box_mesh: faces k and k + 6 are the halves (a, b, c), (a, c, d) of quad k
    quads = [(f[k][0], f[k][1], f[k][2], f[k + 6][2]) for k in range(6)]
    lines = ["# cube", "o cube"] + ["v " + " ".join(repr(float(c)) for c in v)
                                    for v in mesh.vertices_mm]
    lines += ["vt 0 0", "vn 0 0 1"]
    lines += ["f " + " ".join(f"{i + 1}/1" for i in q) for q in quads[:2]]
    lines += ["f " + " ".join(f"{i + 1}//1" for i in q) for q in quads[2:4]]
    lines += ["f " + " ".join(str(i - 8) for i in q) for q in quads[4:]]
    path.write_text("\n".join(lines) + "\n")


def write_stl(path: Path, mesh: Mesh, *, binary: bool) -> None:
    tri = mesh.vertices_mm[mesh.faces]
    if binary:
        dt = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        a = np.zeros(len(tri), dt)
        a["v"] = tri
        path.write_bytes(b"\0" * 80 + np.uint32(len(tri)).tobytes() + a.tobytes())
    else:
        facets = ["facet normal 0 0 0\nouter loop\n"
                  + "".join("vertex " + " ".join(repr(float(c)) for c in v) + "\n" for v in t)
                  + "endloop\nendfacet\n" for t in tri]
        body = "".join(facets)
        path.write_text(f"solid cube\n{body}endsolid cube\n")


def test_all_formats_load_the_same_cube(tmp_path):
    cube = box_mesh(20.0, center_mm=(1.0, 2.0, 3.0))
    want = triangle_set(cube)
    write_ply(tmp_path / "a.ply", cube)
    write_ply(tmp_path / "b.ply", cube, binary=True)
    write_stl(tmp_path / "c.stl", cube, binary=False)
    write_stl(tmp_path / "d.stl", cube, binary=True)
    for name in ("a.ply", "b.ply", "c.stl", "d.stl"):
        m = load_mesh(tmp_path / name)
        assert len(m.vertices_mm) == 8 and triangle_set(m) == want, name
    write_obj(tmp_path / "e.obj", cube)
    obj = load_mesh(tmp_path / "e.obj")
    assert len(obj.faces) == 12 and triangle_set(obj) == want  # quads split into fans
    # big-endian binary PLY with float32 vertices and an extra property
    head = ("ply\nformat binary_big_endian 1.0\ncomment test\nelement vertex 8\n"
            "property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
            "element face 12\nproperty list uchar uint vertex_indices\nend_header\n")
    v = np.zeros(8, [("p", ">f4", 3), ("r", "u1")])
    v["p"] = cube.vertices_mm
    f = np.zeros(12, [("n", "u1"), ("i", ">u4", 3)])
    f["n"], f["i"] = 3, cube.faces
    (tmp_path / "f.ply").write_bytes(head.encode() + v.tobytes() + f.tobytes())
    assert triangle_set(load_mesh(tmp_path / "f.ply")) == want


def test_ras_model_space_flips_x_and_y(tmp_path):
    cube = box_mesh((10.0, 20.0, 30.0), center_mm=(5.0, 6.0, 7.0))
    write_ply(tmp_path / "m.ply", cube)
    ras = load_mesh(tmp_path / "m.ply", model_space="RAS")
    np.testing.assert_array_equal(ras.vertices_mm, cube.vertices_mm * [-1, -1, 1])
    np.testing.assert_array_equal(ras.faces, cube.faces)


@pytest.mark.parametrize("name, content, match", [
    ("m.xyz", b"", "unknown mesh format"),
    ("m.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n", "not a PLY"),
    ("m.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
              b"property float y\nproperty float z\nend_header\n\0\0\0\0", "truncated"),
    ("m.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
              b"property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
              b"end_header\n0 0 0\n3 0 1 2\n", "indices must be in"),
    ("m.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quux x\nend_header\n",
     "property type"),
    ("m.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 x\n", "line 3"),
    ("m.stl", b"nonsense", "not an STL"),
])
def test_bad_meshes(tmp_path, name, content, match):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(InputError, match=match):
        load_mesh(tmp_path / name)
    with pytest.raises(InputError, match="RAS or LPS"):
        load_mesh(tmp_path / name, model_space="XYZ")


def test_registration_file(tmp_path):
    T = Rigid3.from_rodrigues(np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0]))
    np.savetxt(tmp_path / "r.txt", T.as_matrix(), fmt="%.7f")  # rounded as files are
    back = load_registration(tmp_path / "r.txt")
    np.testing.assert_allclose(back.as_matrix(), T.as_matrix(), atol=1e-6)
    inv = load_registration(tmp_path / "r.txt", invert=True)
    np.testing.assert_allclose((inv @ back).as_matrix(), np.eye(4), atol=1e-12)
    M = T.as_matrix()
    M[0, 0] *= 1.1
    np.savetxt(tmp_path / "bad.txt", M)
    with pytest.raises(InputError, match="not a rigid transform"):
        load_registration(tmp_path / "bad.txt")
    np.savetxt(tmp_path / "bad.txt", np.eye(3))
    with pytest.raises(InputError, match="4x4"):
        load_registration(tmp_path / "bad.txt")


def test_style_validation():
    with pytest.raises(InputError, match="unknown overlay mode"):
        OverlayStyle(mode="solid")
    with pytest.raises(InputError, match="alpha"):
        OverlayStyle(alpha=0)
    with pytest.raises(InputError, match="colour"):
        OverlayStyle(colour_bgr=(0, 0, 300))
    with pytest.raises(InputError, match="edge-samples"):
        OverlayStyle(edge_samples=0)


# -- projection and drawing ----------------------------------------------------------------

def test_vertices_project_where_camera_project_puts_them():
    cam = camera(dist=(-0.2, 0.05, 0.001, -0.002, 0.0))
    cube = box_mesh(20.0)
    placed = place_model(marker_pose(), MARKER_FROM_MODEL)
    np.testing.assert_allclose(placed.as_matrix(),
                               marker_pose().as_matrix() @ MARKER_FROM_MODEL.as_matrix())
    px = project_mesh(cam, cube, placed)
    world = marker_pose().apply(MARKER_FROM_MODEL.apply(cube.vertices_mm))
    np.testing.assert_allclose(px, cam.project(world), rtol=0, atol=1e-9)
    # the wireframe (no anti-aliasing) covers the pixel of every projected vertex
    img = np.zeros((cam.height, cam.width), np.uint8)
    style = OverlayStyle(mode="wireframe", colour_bgr=(0, 0, 255), antialias=False,
                         edge_samples=8)
    out = draw_overlay(img, cam, cube, placed, style)
    red = np.all(out == (0, 0, 255), axis=2)
    for u, v in np.round(px).astype(int):
        assert red[v, u]
    # and, with edge samples, the midpoints of the (curved) projected edges
    e = cube.edges
    mid = cam.project((world[e[:, 0]] + world[e[:, 1]]) / 2)
    for u, v in np.round(mid).astype(int):
        assert red[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].any()


def _hull_distance(px: np.ndarray, shape) -> np.ndarray:
    """Signed distance (px) of every pixel centre to the convex hull of px (> 0 inside)."""
    hull = cv2.convexHull(px.astype(np.float32))
    h, w = shape
    d = np.empty((h, w))
    for v in range(h):
        for u in range(0, w):
            d[v, u] = cv2.pointPolygonTest(hull, (float(u), float(v)), True)
    return d


def test_fill_changes_the_image_only_inside_the_silhouette():
    cam = camera()  # pinhole: the silhouette of a convex cube is the hull of its vertices
    cube = box_mesh(20.0)
    placed = place_model(marker_pose(), MARKER_FROM_MODEL)
    px = project_mesh(cam, cube, placed)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 200, (cam.height, cam.width, 3), dtype=np.uint8)
    out = draw_overlay(img, cam, cube, placed, OverlayStyle(colour_bgr=(0, 0, 255), alpha=0.5))
    changed = np.any(out != img, axis=2)
    mask = silhouette_mask(cam, cube, placed) > 0
    assert changed.any()
    np.testing.assert_array_equal(changed, mask)  # red channel always differs inside
    x0, y0 = np.floor(px.min(0)).astype(int) - 3
    x1, y1 = np.ceil(px.max(0)).astype(int) + 3
    assert not changed[:y0].any() and not changed[y1:].any()
    assert not changed[:, :x0].any() and not changed[:, x1:].any()
    d = _hull_distance(px - [x0, y0], (y1 - y0, x1 - x0))
    win = changed[y0:y1, x0:x1]
    assert win[d > 0.75].all() and not win[d < -0.75].any()
    # blending: alpha 0.5 of red over the image
    v, u = np.argwhere(d > 3)[0] + [y0, x0]
    np.testing.assert_allclose(out[v, u], np.round(0.5 * img[v, u] + 0.5 * np.array([0, 0, 255])),
                               atol=1)


def test_behind_the_camera_and_grey_input():
    cam = camera()
    cube = box_mesh(20.0)
    behind = Rigid3(np.eye(3), np.array([0.0, 0.0, -100.0]))
    img = np.full((cam.height, cam.width), 90, np.uint8)
    out = draw_overlay(img, cam, cube, behind, OverlayStyle(mode="both"))
    assert out.shape == (cam.height, cam.width, 3) and np.all(out == 90)
    assert np.all(np.isnan(project_mesh(cam, cube, behind)))
    with pytest.raises(ValueError, match="expected uint8"):
        draw_overlay(np.zeros((10, 10), np.uint8), cam, cube, behind)


# -- CLI ---------------------------------------------------------------------------------------

def _capture(tmp_path: Path, n_frames: int = 2) -> tuple[Path, Rig]:
    left = camera(dist=(-0.05, 0.0, 0.0, 0.0, 0.0))
    R = Rigid3.from_rodrigues(np.array([0, -0.1, 0]), np.zeros(3)).R
    right = camera(dist=(-0.05, 0.0, 0.0, 0.0, 0.0), name="right",
                   cam_from_world=Rigid3(R, -R @ np.array([60.0, 0, 0])))
    rig = Rig((left, right))
    cap = tmp_path / "capture"
    save_rig(rig, cap / "rig.yaml")
    for i in range(n_frames):
        T = marker_pose()
        for k, cam in enumerate(rig.cameras):
            # render_marker_image is a pinhole renderer: render in ideal pixels, then distort
            # the image by remapping (so the detector sees the lens-distorted marker)
            ideal = Camera(cam.name, *SIZE, cam.K, np.zeros(5), cam.cam_from_world)
            corners = ideal.project(T.apply(marker_model_mm(30.0)))
            pin = render_marker_image(corners, SIZE, marker_id=7, seed=10 * i + k)
            uu, vv = np.meshgrid(np.arange(SIZE[0], dtype=float), np.arange(SIZE[1], dtype=float))
            und = cam.undistort_points(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(
                SIZE[1], SIZE[0], 2).astype(np.float32)
            img = cv2.remap(pin, und[..., 0], und[..., 1], cv2.INTER_LINEAR,
                            borderValue=255)
            path = cap / "frames" / f"{i:06d}" / f"{cam.name}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), img)
    return cap, rig


def test_overlay_cli_on_a_tracked_marker(tmp_path, capsys):
    cap, rig = _capture(tmp_path)
    cube = box_mesh(20.0)
    write_ply(tmp_path / "cube.ply", cube, binary=True)
    np.savetxt(tmp_path / "reg.txt", MARKER_FROM_MODEL.as_matrix())
    out = tmp_path / "out"
    assert main(["overlay", str(cap), "--mesh", str(tmp_path / "cube.ply"), "--registration",
                 str(tmp_path / "reg.txt"), "--anchor-marker", "7", "--out", str(out),
                 "--colour", "0,0,255"]) == 0
    summary = json.loads((out / "overlay.json").read_text())
    assert summary["n_frames"] == 2 and summary["frames_drawn"] == 2
    placed = place_model(marker_pose(), MARKER_FROM_MODEL)
    for cam in rig.cameras:
        src = cv2.imread(str(cap / "frames" / "000001" / f"{cam.name}.png"))
        got = cv2.imread(str(out / "overlay" / "000001" / f"{cam.name}.png"))
        changed = np.any(got != src, axis=2)
        true_mask = silhouette_mask(cam, cube, placed) > 0
        k = np.ones((5, 5), np.uint8)
        grown = cv2.dilate(true_mask.astype(np.uint8), k) > 0
        shrunk = cv2.erode(true_mask.astype(np.uint8), k) > 0
        # the tracked pose is within a pixel or two of the truth
        assert changed.any() and not (changed & ~grown).any() and (shrunk <= changed).all()


def test_overlay_cli_video_world_anchor_and_bad_input(tmp_path, capsys):
    cap, rig = _capture(tmp_path, n_frames=2)
    write_ply(tmp_path / "cube.ply", box_mesh(20.0, center_mm=(0, 0, 300)))
    out = tmp_path / "out"
    assert main(["overlay", str(cap), "--mesh", str(tmp_path / "cube.ply"), "--out", str(out),
                 "--video", "--style", "both"]) == 0
    for name in rig.names:
        v = cv2.VideoCapture(str(out / "overlay" / f"{name}.mp4"))
        n = 0
        while v.read()[0]:
            n += 1
        v.release()
        assert n == 2
    assert json.loads((out / "overlay.json").read_text())["anchor"] == "world"
    mesh = str(tmp_path / "cube.ply")
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    cases = [
        (["--registration", str(tmp_path / "bad.txt")], "4x4"),
        (["--anchor-body", "Ref"], "no --rigid-body Ref"),
        (["--alpha", "2"], "alpha"),
        (["--colour", "1,2"], "colour"),
    ]
    for extra, match in cases:
        assert main(["overlay", str(cap), "--mesh", mesh, "--out", str(out), *extra]) == 2
        assert match in capsys.readouterr().err
    assert main(["overlay", str(cap), "--mesh", str(tmp_path / "none.ply"), "--out",
                 str(out)]) == 2
    assert "cannot read mesh" in capsys.readouterr().err
