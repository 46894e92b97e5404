"""Dataset loaders, frame selection and malformed-input errors."""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from semcond_core.datasets import DATASETS, Dataset, PosedImage, load_dataset, register_dataset, select_frames
from semcond_core.datasets.selection import read_split_file
from semcond_core.errors import DatasetError
from semcond_core.types import Camera, Pose

CAM = Camera("PINHOLE", 640, 480, (500.0, 500.0, 319.5, 239.5))


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _fundamental(a: PosedImage, b: PosedImage) -> np.ndarray:
    rel = b.cam_from_world @ a.cam_from_world.inverse()
    E = _skew(rel.t) @ rel.R
    return np.linalg.inv(b.camera.K).T @ E @ np.linalg.inv(a.camera.K)


def _sampson(F, p1, p2):
    x1 = np.concatenate([p1, np.ones((len(p1), 1))], 1)
    x2 = np.concatenate([p2, np.ones((len(p2), 1))], 1)
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = np.einsum("ij,ij->i", x2, Fx1) ** 2
    return np.sqrt(num / (Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2))


def _sift_matches(a: PosedImage, b: PosedImage):
    sift = cv2.SIFT_create(nfeatures=1500)
    k1, d1 = sift.detectAndCompute(cv2.cvtColor(a.load_image(), cv2.COLOR_BGR2GRAY), None)
    k2, d2 = sift.detectAndCompute(cv2.cvtColor(b.load_image(), cv2.COLOR_BGR2GRAY), None)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in (p for p in knn if len(p) == 2) if m.distance < 0.75 * n.distance]
    p1 = np.array([k1[m.queryIdx].pt for m in good])
    p2 = np.array([k2[m.trainIdx].pt for m in good])
    return p1, p2


# ------------------------------------------------------------------------------------------ strecha

@pytest.mark.parametrize("scene,count,pair", [("fountain-P11", 11, ("0004.jpg", "0005.jpg")),
                                              ("Herz-Jesus-P25", 25, ("0010.jpg", "0011.jpg"))])
def test_strecha_epipolar(shared_data, scene, count, pair):
    ds = load_dataset(f"strecha:{shared_data / 'strecha' / scene}")
    assert ds.kind == "strecha" and len(ds) == count and ds.has_poses
    a, b = ds.by_name(pair[0]), ds.by_name(pair[1])
    assert (a.camera.width, a.camera.height) == a.load_image().shape[1::-1]
    p1, p2 = _sift_matches(a, b)
    assert len(p1) > 100
    err = _sampson(_fundamental(a, b), p1, p2)
    assert np.median(err) < 1.0, f"median Sampson error {np.median(err):.3f} px"
    # the same check with another frame's pose must fail: the check can tell right from wrong
    wrong = PosedImage(b.name, b.camera, ds[(ds.names.index(b.name) + 3) % len(ds)].cam_from_world, b.image_path)
    assert np.median(_sampson(_fundamental(a, wrong), p1, p2)) > 5.0


def test_strecha_camera_file_values(shared_data):
    root = shared_data / "strecha" / "fountain-P11"
    im = load_dataset(f"strecha:{root}").by_name("0004.jpg")
    vals = np.loadtxt(root / "gt_dense_cameras" / "0004.jpg.camera", max_rows=8)
    np.testing.assert_allclose(im.camera.K, vals[0:3], atol=1e-9)
    np.testing.assert_allclose(im.cam_from_world.R, vals[4:7].T, atol=1e-5)   # R in the file is camera-to-world
    np.testing.assert_allclose(im.cam_from_world.center, vals[7], atol=1e-6)
    assert im.image_path == root / "images" / "0004.jpg"


def _strecha_scene(tmp_path: Path, camera_text: str) -> Path:
    (tmp_path / "gt_dense_cameras").mkdir(parents=True)
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "0000.jpg"), np.zeros((20, 30, 3), np.uint8))
    (tmp_path / "gt_dense_cameras" / "0000.jpg.camera").write_text(camera_text)
    return tmp_path


GOOD_CAMERA = "100 0 15\n0 100 10\n0 0 1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 2 3\n30 20\n"


def test_strecha_synthetic_file_and_errors(tmp_path):
    ds = load_dataset(f"strecha:{_strecha_scene(tmp_path / 'ok', GOOD_CAMERA)}")
    np.testing.assert_allclose(ds[0].cam_from_world.center, [1, 2, 3])
    bad_row = GOOD_CAMERA.replace("0 0 0\n", "0 0\n", 1)
    with pytest.raises(DatasetError, match=r"0000\.jpg\.camera, line 4: expected 3 values"):
        load_dataset(f"strecha:{_strecha_scene(tmp_path / 'a', bad_row)}")
    with pytest.raises(DatasetError, match=r"0000\.jpg\.camera: expected 9 lines"):
        load_dataset(f"strecha:{_strecha_scene(tmp_path / 'b', GOOD_CAMERA.rsplit('30 20', 1)[0])}")
    not_rot = GOOD_CAMERA.replace("1 0 0\n0 1 0", "2 0 0\n0 1 0", 1)
    with pytest.raises(DatasetError, match=r"0000\.jpg\.camera, lines 5-7 \(R\): not a rotation"):
        load_dataset(f"strecha:{_strecha_scene(tmp_path / 'c', not_rot)}")
    root_d = _strecha_scene(tmp_path / "d", GOOD_CAMERA)
    (root_d / "images" / "0000.jpg").unlink()
    with pytest.raises(DatasetError, match=r"image 0000\.jpg .* not found"):
        load_dataset(f"strecha:{root_d}")


# ------------------------------------------------------------------------------------------ 7-Scenes

def test_7scenes_splits_counts_poses(shared_data):
    root = shared_data / "7scenes-sample" / "stairs"
    ds = load_dataset(f"7scenes:{root}")
    assert ds.kind == "7scenes" and len(ds) == 12 and ds.has_poses
    assert ds[0].name == "seq-01/frame-000000.color.jpg"
    assert ds[0].camera.params == (585.0, 585.0, 320.0, 240.0)
    assert ds.splits == {"train": {"seq-02", "seq-03"}, "test": {"seq-01", "seq-04"}}
    train, test = load_dataset(f"7scenes:{root}", "train"), load_dataset(f"7scenes:{root}", "test")
    assert {n.split("/")[0] for n in train.names} == {"seq-02", "seq-03"} and len(train) == 6
    assert {n.split("/")[0] for n in test.names} == {"seq-01", "seq-04"} and len(test) == 6
    assert len(load_dataset(f"7scenes:{root}", "every=5")) == 3
    for im in ds:
        T = np.loadtxt(im.image_path.with_name(im.image_path.name.replace(".color.jpg", ".pose.txt")))
        R = im.cam_from_world.R
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(im.cam_from_world.center, T[:3, 3], atol=1e-9)  # pose.txt is camera-to-world
        np.testing.assert_allclose(R.T, T[:3, :3], atol=1e-3)
        assert im.depth_path is not None and im.depth_path.name.endswith(".depth.png")


def _reproject(a: PosedImage, b: PosedImage, step: int = 15):
    d = a.load_depth()
    v, u = np.nonzero(d > 0)
    u, v = u[::step], v[::step]
    z = d[v, u].astype(np.float64)
    xy = a.camera.unproject(np.stack([u, v], 1).astype(np.float64))
    Xw = a.cam_from_world.inverse().transform(np.concatenate([xy, np.ones((len(xy), 1))], 1) * z[:, None])
    Xb = b.cam_from_world.transform(Xw)
    p = b.camera.project(Xb)
    w, h = b.camera.width, b.camera.height
    inside = (Xb[:, 2] > 0) & (p[:, 0] > -0.5) & (p[:, 0] < w - 0.5) & (p[:, 1] > -0.5) & (p[:, 1] < h - 0.5)
    return Xw, Xb, p, inside


def test_7scenes_depth_reprojection(shared_data):
    ds = load_dataset(f"7scenes:{shared_data / '7scenes-sample' / 'stairs'}")
    for seq in ("seq-01", "seq-02", "seq-03", "seq-04"):
        a, b = ds.by_name(f"{seq}/frame-000000.color.jpg"), ds.by_name(f"{seq}/frame-000002.color.jpg")
        depth = a.load_depth()
        assert depth.dtype == np.float32 and depth.shape == (480, 640)
        assert 0.2 < np.median(depth[depth > 0]) < 6.0          # metres, not millimetres
        _, Xb, p, inside = _reproject(a, b)
        assert inside.mean() > 0.8, seq
        db = b.load_depth()
        ip = np.rint(p[inside]).astype(int)
        zb = db[ip[:, 1], ip[:, 0]]
        ok = zb > 0
        rel = np.abs(zb[ok] - Xb[inside][ok, 2]) / zb[ok]
        # seq-04 moves ~5 cm / 2°: an inverted pose convention gives ~8 % median error there
        assert np.median(rel) < 0.02 and np.mean(rel < 0.05) > 0.9, (seq, np.median(rel))


def _tiny_7scenes(root: Path, pose_text: str | None = None) -> Path:
    seq = root / "seq-01"
    seq.mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(seq / f"frame-{i:06d}.color.png"), np.full((48, 64, 3), 80, np.uint8))
        T = np.eye(4)
        T[:3, 3] = [i, 0, 0]
        (seq / f"frame-{i:06d}.pose.txt").write_text(
            pose_text if (pose_text is not None and i == 1) else "\n".join(" ".join(map(str, r)) for r in T))
    return root


def test_7scenes_malformed_pose_and_intrinsics(tmp_path, caplog):
    root = _tiny_7scenes(tmp_path / "ok")
    with caplog.at_level(logging.WARNING):
        ds = load_dataset(f"7scenes:{root}")
    assert ds[0].camera.width == 64 and "rescaling" in caplog.text   # default intrinsics rescaled + warning
    np.testing.assert_allclose(ds[1].cam_from_world.center, [1, 0, 0])
    assert ds[0].depth_path is None and ds[0].load_depth() is None
    (root / "intrinsics.txt").write_text("60 61 31.5 23.5 64 48\n")
    assert load_dataset(f"7scenes:{root}")[0].camera.params == (60.0, 61.0, 31.5, 23.5)
    (root / "intrinsics.txt").write_text("60 61 31.5 23.5 640 480\n")
    with pytest.raises(DatasetError, match="intrinsics.txt says 640x480"):
        load_dataset(f"7scenes:{root}")
    with pytest.raises(DatasetError, match="train/test splits"):
        load_dataset(f"7scenes:{_tiny_7scenes(tmp_path / 'nosplit')}", "train")

    three_rows = "1 0 0 0\n0 1 0 0\n0 0 1 0\n"
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt: expected a 4×4 matrix"):
        load_dataset(f"7scenes:{_tiny_7scenes(tmp_path / 'a', three_rows)}")
    short_row = "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n"
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt, line 2: expected 4 values"):
        load_dataset(f"7scenes:{_tiny_7scenes(tmp_path / 'b', short_row)}")
    scaled = "2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n"
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt .*not a rotation"):
        load_dataset(f"7scenes:{_tiny_7scenes(tmp_path / 'c', scaled)}")
    reflection = "-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    with pytest.raises(DatasetError, match=r"not a rotation"):
        load_dataset(f"7scenes:{_tiny_7scenes(tmp_path / 'd', reflection)}")
    text = "1 0 0 0\n0 1 0 zero\n0 0 1 0\n0 0 0 1\n"
    with pytest.raises(DatasetError, match=r"line 2: expected numbers"):
        load_dataset(f"7scenes:{_tiny_7scenes(tmp_path / 'e', text)}")


def test_split_file_errors(tmp_path):
    p = tmp_path / "TrainSplit.txt"
    p.write_text("sequence1\nsequence12\n")
    assert read_split_file(p) == {"seq-01", "seq-12"}
    p.write_text("sequence1\nseq2\n")
    with pytest.raises(DatasetError, match=r"TrainSplit\.txt, line 2: expected 'sequenceN'"):
        read_split_file(p)


# ------------------------------------------------------------------------------------------ selection

def _images(names):
    return [PosedImage(n, CAM, None, None) for n in names]


def test_select_frames():
    names = [f"seq-0{s}/frame-{i:06d}.color.png" for s in (2, 1) for i in range(4)]
    imgs = _images(names)
    srt = sorted(names)
    pick = lambda sel, splits=None: [im.name for im in select_frames(imgs, sel, splits)]  # noqa: E731
    assert pick("all") == srt
    assert pick("even") == srt[0::2] and pick("odd") == srt[1::2]
    assert pick("every=3") == [srt[0], srt[3], srt[6]] and pick("every=1") == srt
    assert pick(" EVEN ") == srt[0::2]
    splits = {"train": {"seq-01"}, "test": {"seq-02"}}
    assert pick("train", splits) == srt[:4] and pick("test", splits) == srt[4:]
    for bad in ("", "evn", "every=0", "every=-2", "every=x", "every", "train,test", "every=3.5"):
        with pytest.raises(DatasetError, match="all | even | odd"):
            select_frames(imgs, bad)
    with pytest.raises(DatasetError, match="splits"):
        select_frames(imgs, "train")
    natural = _images(["img10.png", "img2.png", "img1.png"])
    assert [im.name for im in select_frames(natural, "all")] == ["img1.png", "img2.png", "img10.png"]


def test_dataset_container(tmp_path):
    imgs = tuple(_images(["b", "a"]))
    ds = Dataset("x", tmp_path, imgs)
    assert len(ds) == 2 and ds[1].name == "a" and ds.by_name("a") is imgs[1] and "a" in ds
    assert [im.name for im in ds] == ["b", "a"] and not ds.has_poses
    with pytest.raises(DatasetError, match="no frame named 'zz'"):
        ds.by_name("zz")
    with pytest.raises(DatasetError, match="duplicate frame name"):
        Dataset("x", tmp_path, imgs + imgs[:1])
    posed = Dataset("x", tmp_path, (PosedImage("p", CAM, Pose.identity(), None),))
    assert posed.has_poses and not Dataset("x", tmp_path, ()).has_poses
    with pytest.raises(DatasetError, match="matched no frames"):
        posed.select("odd")


def test_posed_image_io(tmp_path):
    raw = np.array([[0, 65535, 1500], [1, 2, 3000]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    im = PosedImage("n", CAM, None, tmp_path / "missing.png", tmp_path / "d.png")
    depth = im.load_depth()
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, [[0, 0, 1.5], [0.001, 0.002, 3.0]], atol=1e-6)
    with pytest.raises(DatasetError, match="missing.png"):
        im.load_image()
    (tmp_path / "junk.png").write_text("not a png")
    with pytest.raises(DatasetError, match="junk.png"):
        PosedImage("n", CAM, None, tmp_path / "junk.png").load_image()
    cv2.imwrite(str(tmp_path / "g.png"), np.full((5, 7), 9, np.uint8))
    img = PosedImage("n", CAM, None, tmp_path / "g.png").load_image()
    assert img.shape == (5, 7, 3) and img.dtype == np.uint8


# ------------------------------------------------------------------------------------------ COLMAP

def _rigid(pycolmap, R, t):
    q = Pose(R, t).qvec  # w x y z
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), np.asarray(t, float))


def test_colmap_text_and_binary(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=64, height=48,
                                                    params=[50.0, 52.0, 32.5, 24.25], camera_id=1))
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=80, height=60,
                                                    params=[70.0, 40.0, 30.0, 0.01], camera_id=2))
    poses = {}
    for i, cid in ((1, 1), (2, 2), (3, 1)):
        A = rng.normal(size=(3, 3))
        R = np.linalg.qr(A)[0] * np.sign(np.linalg.det(np.linalg.qr(A)[0]))
        t = rng.normal(size=3)
        poses[f"im{i}.png"] = (R, t, cid)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"im{i}.png", camera_id=cid, image_id=i),
                                         _rigid(pycolmap, R, t))
    text_dir, bin_dir = tmp_path / "text", tmp_path / "bin"
    (text_dir / "sparse").mkdir(parents=True)
    (bin_dir / "images").mkdir(parents=True)
    rec.write_text(str(text_dir / "sparse"))
    rec.write_binary(str(bin_dir))
    (text_dir / "images").mkdir()
    for name in poses:
        cv2.imwrite(str(text_dir / "images" / name), np.zeros((4, 4, 3), np.uint8))
        cv2.imwrite(str(bin_dir / "images" / name), np.zeros((4, 4, 3), np.uint8))
    X = np.array([[0.1, -0.2, 5.0], [0.3, 0.1, 4.0]])
    for root in (text_dir, bin_dir):
        ds = load_dataset(f"colmap:{root}")
        assert ds.kind == "colmap" and len(ds) == 3 and ds.has_poses
        assert ds.by_name("im1.png").camera.params == (50.0, 52.0, 32.0, 23.75)      # −0.5 px
        assert ds.by_name("im2.png").camera.model == "SIMPLE_RADIAL"
        assert ds.by_name("im2.png").camera.params == (70.0, 39.5, 29.5, 0.01)
        for name, (R, t, cid) in poses.items():
            im = ds.by_name(name)
            np.testing.assert_allclose(im.cam_from_world.R, R, atol=1e-9)
            np.testing.assert_allclose(im.cam_from_world.t, t, atol=1e-9)
            assert im.image_path == root / "images" / name
            # pixels agree with COLMAP's projection up to the +0.5 convention
            cam = rec.cameras[cid]
            ours = im.camera.project(X) + 0.5              # X: points in the camera frame
            np.testing.assert_allclose(ours, cam.img_from_cam(X), atol=1e-6)
    from semcond_core.datasets.colmap_model import camera_to_colmap

    back = camera_to_colmap(ds.by_name("im2.png").camera, camera_id=5)
    assert back.model_name == "SIMPLE_RADIAL" and back.camera_id == 5
    np.testing.assert_allclose(back.params, [70.0, 40.0, 30.0, 0.01])
    (text_dir / "images" / "im2.png").unlink()
    with pytest.raises(DatasetError, match="image file 'im2.png' not found"):
        load_dataset(f"colmap:{text_dir}")
    with pytest.raises(DatasetError, match="no COLMAP model"):
        load_dataset(f"colmap:{tmp_path}")


# ------------------------------------------------------------------------------------------ folder & registry

def test_folder(tmp_path, caplog):
    for n in ("b10.jpg", "b2.png", "a.JPG"):
        cv2.imwrite(str(tmp_path / n), np.zeros((30, 40, 3), np.uint8))
    (tmp_path / "notes.txt").write_text("x")
    with caplog.at_level(logging.WARNING):
        ds = load_dataset(f"folder:{tmp_path}")
    assert ds.names == ("a.JPG", "b2.png", "b10.jpg") and not ds.has_poses
    # no intrinsics.txt: COLMAP's prior f = 1.2·max(W, H), SIMPLE_RADIAL, refined by SfM (issue #16)
    assert ds[0].camera.params == (48.0, 19.5, 14.5, 0.0) and ds[0].camera_prior is not None
    assert "refines by SfM" in caplog.text and "map's camera" in caplog.text
    assert "`map build --intrinsics FILE`" in caplog.text      # the one command that takes it (localize does not)
    (tmp_path / "intrinsics.txt").write_text("# fx fy cx cy w h\n33 34 20 15 40 30\n")
    fixed = load_dataset(f"folder:{tmp_path}", "odd")[0]
    assert fixed.camera.params == (33.0, 34.0, 20.0, 15.0) and fixed.camera_prior is None
    (tmp_path / "intrinsics.txt").write_text("33 34 20 15\n")
    with pytest.raises(DatasetError, match=r"intrinsics\.txt, line 1: expected 6 values"):
        load_dataset(f"folder:{tmp_path}")


def test_load_dataset_errors(tmp_path):
    for spec in ("nokind", "7scenes:", "weird:/x"):
        with pytest.raises(DatasetError, match="7scenes:PATH.*strecha:PATH.*synthetic:NAME"):
            load_dataset(spec)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(f"7scenes:{tmp_path / 'nope'}")
    with pytest.raises(DatasetError, match="no seq-XX"):
        load_dataset(f"7scenes:{tmp_path}")
    assert {"7scenes", "strecha", "colmap", "folder", "synthetic", "bag"} <= set(DATASETS)
    register_dataset("nomod", "semcond_core.datasets._no_such_module:load")
    try:
        with pytest.raises(DatasetError, match="'nomod' is not available: module semcond_core.datasets._no_such"):
            load_dataset("nomod:x")
    finally:
        del DATASETS["nomod"]


# ----------------------------------------------------------------------------- JPEGs cut short

def _with_thumbnail(jpeg: bytes, thumbnail: bytes) -> bytes:
    """``jpeg`` with an APP1 segment holding a whole JPEG (its own SOS and EOI), as an EXIF thumbnail sits."""
    import struct

    body = b"Exif\0\0" + thumbnail
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]


def test_a_jpeg_cut_short_is_refused_not_decoded_half_grey(shared_data, tmp_path):
    """cv2 decodes a truncated JPEG without an error (libjpeg only warns on stderr), the missing rows grey: a map
    or a query silently lost part of an image. Every JPEG of the shared data is complete; cut, each is refused."""
    from semcond_core.datasets.base import read_color_image
    from semcond_core.image_header import jpeg_cut_short

    files = sorted(p for p in shared_data.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg"))
    assert len(files) > 1000
    for f in files:
        data = f.read_bytes()
        assert not jpeg_cut_short(data), f
        assert jpeg_cut_short(data[: len(data) * 4 // 5]) and jpeg_cut_short(data[:-2]), f
    real = cv2.imread(str(files[0]))
    ok, prog = cv2.imencode(".jpg", real, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    ok, small = cv2.imencode(".jpg", real[:32, :32])
    whole = _with_thumbnail(files[0].read_bytes(), small.tobytes())
    for data in (prog.tobytes(), whole):
        assert not jpeg_cut_short(data) and jpeg_cut_short(data[: len(data) // 2])
    assert not jpeg_cut_short(whole + b"\0\0ftypmp42 a motion photo's video after the EOI")
    ok, png = cv2.imencode(".png", real)
    assert not jpeg_cut_short(png.tobytes()) and not jpeg_cut_short(b"")
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    assert cv2.imread(str(cut)).shape == real.shape                       # what cv2 makes of it: no error
    with pytest.raises(DatasetError, match=r"cut\.jpg is cut short .*copy it again or leave it out"):
        PosedImage("cut.jpg", Camera("PINHOLE", real.shape[1], real.shape[0], (1, 1, 1, 1)), None, cut).load_image()
    (tmp_path / "whole.jpg").write_bytes(whole)
    np.testing.assert_array_equal(read_color_image(tmp_path / "whole.jpg"), cv2.imread(str(tmp_path / "whole.jpg")))
    with pytest.raises(DatasetError, match="cannot read image .*missing"):
        read_color_image(tmp_path / "missing.jpg")
