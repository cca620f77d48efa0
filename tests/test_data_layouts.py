"""Every named layout on a small fake tree built with the real file formats."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stereomamba.data import LayoutError, build_dataset, io
from stereomamba.data.layouts import read_list, write_sceneflow_lists

H, W = 10, 14


def _img(path, seed=0, h=H, w=W):
    io.write_image(path, np.random.default_rng(seed).random((h, w, 3)))


def _pair(left, right, seed=0, h=H, w=W):
    _img(left, seed, h, w)
    _img(right, seed + 100, h, w)


def _sceneflow_tree(root, render_pass="cleanpass"):
    disp = np.full((H, W), 7.25, np.float32)
    layout = {
        ("FlyingThings3D", "TRAIN/A/0000"): 2, ("FlyingThings3D", "TRAIN/B/0001"): 1,
        ("FlyingThings3D", "TEST/A/0000"): 2, ("Monkaa", "funnyworld_x2"): 2,
        ("Driving", "35mm_focallength/scene_forwards/fast"): 1,
    }
    for (subset, rel), n in layout.items():
        for i in range(n):
            stem = f"{6 + i:04d}"
            frames = root / subset / f"frames_{render_pass}" / rel
            _pair(frames / "left" / f"{stem}.png", frames / "right" / f"{stem}.png", i)
            io.write_pfm(root / subset / "disparity" / rel / "left" / f"{stem}.pfm", disp)
    # a frame without disparity is not a training pair
    _img(root / "Monkaa" / f"frames_{render_pass}" / "funnyworld_x2" / "left" / "9999.png")


def test_sceneflow_lists_and_dataset(tmp_path):
    _sceneflow_tree(tmp_path)
    with pytest.warns(UserWarning, match=r"Monkaa: 1 left frame\(s\) without a right image or disparity.*9999"):
        counts = write_sceneflow_lists(tmp_path, tmp_path / "lists", allow_incomplete=True)
    assert counts == {"train": {"FlyingThings3D": 3, "Monkaa": 2, "Driving": 1}, "test": {"FlyingThings3D": 2}}
    rows = read_list(tmp_path / "lists" / "sceneflow_cleanpass_train.txt")
    assert rows[0] == ("FlyingThings3D/frames_cleanpass/TRAIN/A/0000/left/0006.png",
                       "FlyingThings3D/frames_cleanpass/TRAIN/A/0000/right/0006.png",
                       "FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm")
    assert any(r[0].startswith("Monkaa/") for r in rows) and any(r[0].startswith("Driving/") for r in rows)
    test = build_dataset("sceneflow", tmp_path, split="test")
    assert len(test) == 2 and float(test[0]["disparity"][0, 0]) == 7.25
    listed = build_dataset("sceneflow", tmp_path, split="train",
                           list_file=tmp_path / "lists" / "sceneflow_cleanpass_train.txt")
    assert len(listed) == 6
    with pytest.raises(LayoutError, match="FlyingThings3D"):
        build_dataset("sceneflow", tmp_path / "lists", split="test")


def _scared_tree(root):
    calib = {"P1": {"type_id": "opencv-matrix", "rows": 3, "cols": 4, "dt": "d",
                    "data": [1000, 0, 600, 0, 0, 1000, 500, 0, 0, 0, 1, 0]},
             "P2": {"type_id": "opencv-matrix", "rows": 3, "cols": 4, "dt": "d",
                    "data": [1000, 0, 600, -4300, 0, 1000, 500, 0, 0, 0, 1, 0]}}
    disp = np.full((H, W), 260.5)
    for top, ds_name, datasets, keyframes, frames in (("training_data", "dataset{}", (1, 2, 3, 4, 6, 7), range(1, 6), 2),
                                                       ("test_data", "dataset_{}", (8, 9), range(5), 3)):
        for d in datasets:
            for k in keyframes:
                kf = root / top / ds_name.format(d) / f"keyframe_{k}"
                kf.mkdir(parents=True)
                (kf / "stereo_calib.json").write_text(json.dumps(calib))
                for f in range(frames):
                    data = kf / "data"
                    _pair(data / "left_rectified" / f"{f:06d}.png", data / "right_rectified" / f"{f:06d}.png", f)
                    io.write_disparity_png(data / "disparity" / f"{f:06d}.png", disp, 128)


def test_scared_processed(tmp_path):
    _scared_tree(tmp_path)
    train = build_dataset("scared", tmp_path, split="train")
    assert len(train) == 25  # frame 000000 of 5 keyframes of datasets 1, 2, 3, 6, 7 (not 4)
    assert {e.extra["dataset"] for e in train.entries} == {1, 2, 3, 6, 7}
    assert all(e.name.endswith("/000000") for e in train.entries)
    with pytest.warns(UserWarning, match="5,909"):
        test = build_dataset("scared", tmp_path, split="test")
    assert len(test) == 30
    s = test[4]
    assert (s["dataset"], s["keyframe"], s["frame"]) == (8, 1, 1)
    assert float(s["disparity"][0, 0]) == 260.5  # beyond 255: the x128 encoding
    assert s["calib"]["fx"] == 1000 and s["calib"]["baseline"] == pytest.approx(4.3)
    # the split's own folder as the root reads the same frames
    with pytest.warns(UserWarning, match="5,909"):
        assert [e.name for e in build_dataset("scared", tmp_path / "test_data").entries] == [e.name for e in test.entries]
    assert len(build_dataset("scared", tmp_path / "training_data", split="train")) == 25
    assert len(build_dataset("scared", tmp_path / "training_data")) == 25  # the folder says the split
    with pytest.warns(UserWarning, match="5,909"):
        assert len(build_dataset("auto", tmp_path / "test_data")) == 30
    # a folder that is only named test_data is not taken for SCARED
    _pair(tmp_path / "other" / "test_data" / "datasetA" / "left" / "0.png",
          tmp_path / "other" / "test_data" / "datasetA" / "right" / "0.png", 0)
    from stereomamba.data.layouts import detect_layout

    assert detect_layout(tmp_path / "other" / "test_data") != "scared"


@pytest.mark.parametrize("year,names", [("kitti2015", ("image_2", "image_3", "disp_occ_0", "disp_noc_0")),
                                        ("kitti2012", ("colored_0", "colored_1", "disp_occ", "disp_noc"))])
def test_kitti(tmp_path, year, names):
    tr = tmp_path / "training"
    for i in range(3):
        _pair(tr / names[0] / f"{i:06d}_10.png", tr / names[1] / f"{i:06d}_10.png", i)
        _img(tr / names[0] / f"{i:06d}_11.png")
        io.write_disparity_png(tr / names[2] / f"{i:06d}_10.png", np.full((H, W), 10.5), 256)
        io.write_disparity_png(tr / names[3] / f"{i:06d}_10.png", np.full((H, W), 3.0), 256)
    # KITTI 2015 training 000000's rectified projections (2012 files name them P2 / P3)
    p_left = "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
    p_right = "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03"
    folder, keys = ("calib_cam_to_cam", ("P_rect_02", "P_rect_03")) if year == "kitti2015" else ("calib", ("P2", "P3"))
    (tr / folder).mkdir()
    (tr / folder / "000000.txt").write_text(f"calib_time: 09-Jan-2012 13:57:47\n{keys[0]}: {p_left}\n{keys[1]}: {p_right}\n")
    ds = build_dataset(year, tmp_path)
    assert len(ds) == 3 and float(ds[0]["disparity"][2, 2]) == 10.5
    calib = ds[0]["calib"]
    assert calib["fx"] == 721.5377 and calib["baseline"] == pytest.approx((44.85728 + 339.5242) / 721.5377)
    assert "calib" not in ds[1]
    assert float(build_dataset(year, tmp_path, occ=False)[1]["disparity"][2, 2]) == 3.0
    # the split folder itself as the root (a copy of training/)
    flat = build_dataset(year, tmp_path / "training")
    assert [e.name for e in flat.entries] == [e.name for e in ds.entries] and "calib" in flat[0]
    (tmp_path / "empty").mkdir()
    with pytest.raises(LayoutError, match=names[0]):
        build_dataset(year, tmp_path / "empty")


def _merge_sceneflow(split_root, merged):
    """Move a per-subset tree into the merged layout the official archives extract to."""
    for subset in ("FlyingThings3D", "Monkaa", "Driving"):
        for kind in ("frames_cleanpass", "disparity"):
            for child in (split_root / subset / kind).iterdir():
                (merged / kind).mkdir(parents=True, exist_ok=True)
                child.rename(merged / kind / child.name)
    return merged


def test_sceneflow_merged_root(tmp_path):
    # the official archives extracted into one folder: frames_cleanpass/{TRAIN,TEST,<Monkaa scene>,
    # <Driving focal length>}/..., disparity/... beside it (what GwcNet's and PSMNet's lists expect)
    _sceneflow_tree(tmp_path / "split")
    merged = _merge_sceneflow(tmp_path / "split", tmp_path / "merged")
    from stereomamba.data.layouts import detect_layout, sceneflow_list

    assert detect_layout(merged) == "sceneflow"
    with pytest.warns(UserWarning, match="Monkaa"):
        train = sceneflow_list(merged, "train")
    assert len(train) == 6 and len(sceneflow_list(merged, "test")) == 2
    subsets = [r[0].split("/")[1] for r in train]
    assert subsets.count("TRAIN") == 3 and "funnyworld_x2" in subsets and "35mm_focallength" in subsets
    assert build_dataset("sceneflow", merged, split="test")[0]["disparity"][0, 0] == 7.25
    # a stored list written for per-subset folders finds the same files in a merged root
    (tmp_path / "list.txt").write_text("FlyingThings3D/frames_cleanpass/TEST/A/0000/left/0006.png "
                                       "FlyingThings3D/frames_cleanpass/TEST/A/0000/right/0006.png "
                                       "FlyingThings3D/disparity/TEST/A/0000/left/0006.pfm\n")
    listed = build_dataset("sceneflow", merged, split="test", list_file=tmp_path / "list.txt")
    assert len(listed) == 1 and listed.entries[0].left == merged / "frames_cleanpass/TEST/A/0000/left/0006.png"


def test_middlebury_conventions(tmp_path):
    # 2014: im0/im1/disp0GT.pfm (+ nocc mask and calib)
    s14 = tmp_path / "Adirondack"
    _pair(s14 / "im0.png", s14 / "im1.png")
    disp = np.full((H, W), 30.5, np.float32)
    disp[0, :] = np.inf
    io.write_pfm(s14 / "disp0GT.pfm", disp)
    mask = np.full((H, W), 255, np.uint8)
    mask[5:, :] = 128
    cv2.imwrite(str(s14 / "mask0nocc.png"), mask)
    (s14 / "calib.txt").write_text("cam0=[100 0 7; 0 100 5; 0 0 1]\ncam1=[100 0 9; 0 100 5; 0 0 1]\n"
                                   "doffs=2\nbaseline=176.252\nwidth=14\nheight=10\nndisp=64\n")
    # 2005/06 third size: view1/view5/disp1 stored /3 relative to full-size disparities
    s05 = tmp_path / "Art"
    _pair(s05 / "view1.png", s05 / "view5.png")
    cv2.imwrite(str(s05 / "disp1.png"), np.full((H, W), 90, np.uint8))
    # 2003 quarter size: im2/im6/disp2 (pgm), value / 4
    s03 = tmp_path / "Cones"
    _pair(s03 / "im2.ppm", s03 / "im6.ppm")
    cv2.imwrite(str(s03 / "disp2.pgm"), np.full((H, W), 200, np.uint8))
    (tmp_path / "notes").mkdir()
    ds = build_dataset("middlebury", tmp_path)
    samples = {ds.entries[i].name: ds[i] for i in range(len(ds))}
    assert set(samples) == {"Adirondack", "Art", "Cones"}
    a = samples["Adirondack"]
    assert float(a["disparity"][3, 3]) == 30.5 and not a["valid"][0].any() and a["valid"][6].all()
    assert a["calib"]["baseline"] == 176.252 and a["calib"]["doffs"] == 2
    assert float(samples["Art"]["disparity"][0, 0]) == 30.0  # 90 / 3 (width 14 < 550: third size)
    assert float(samples["Cones"]["disparity"][0, 0]) == 50.0
    a = build_dataset("middlebury", s14, nonocc=True)[0]
    assert not a["valid"][6].any() and a["valid"][3].all()
    # non-occluded scoring where a scene has no mask is an error, not every pixel scored quietly
    with pytest.raises(LayoutError, match="Art.*mask0nocc|mask0nocc.*2005"):
        build_dataset("middlebury", tmp_path, nonocc=True)
    (s14 / "mask0nocc.png").unlink()
    with pytest.raises(LayoutError, match="Adirondack: nonocc=True needs"):
        build_dataset("middlebury", s14, nonocc=True)
    single = build_dataset("middlebury", s14)
    assert len(single) == 1
    with pytest.raises(LayoutError, match="im0.png"):
        build_dataset("middlebury", tmp_path / "notes")


def test_middlebury_2003_multiview_download_reads_im2_im6(tmp_path):
    # the full 2001/2003 downloads hold nine views im0..im8 and disp2/disp6: im0/im1 (2014's
    # names) must not win, or the pair would be the wrong views without ground truth
    scene = tmp_path / "teddy"
    for i in range(9):
        _pair(scene / f"im{i}.ppm", scene / "unused.ppm")
    _pair(scene / "im2.ppm", scene / "im6.ppm")
    cv2.imwrite(str(scene / "disp2.pgm"), np.full((H, W), 200, np.uint8))
    cv2.imwrite(str(scene / "disp6.pgm"), np.full((H, W), 100, np.uint8))
    ds = build_dataset("middlebury", tmp_path)
    entry = ds.entries[0]
    assert (entry.left.name, entry.right.name, entry.disparity.name) == ("im2.ppm", "im6.ppm", "disp2.pgm")
    assert float(ds[0]["disparity"][0, 0]) == 50.0
    # 2001's Venus/Sawtooth store x8: factor 2 on top of the x4
    assert float(build_dataset("middlebury", tmp_path, factor=2.0)[0]["disparity"][0, 0]) == 25.0
    # with a 2014 ground truth present the folder is read as 2014
    io.write_pfm(scene / "disp0.pfm", np.full((H, W), 7.0, np.float32))
    assert build_dataset("middlebury", tmp_path).entries[0].left.name == "im0.ppm"


def test_eth3d_with_separate_gt(tmp_path):
    scene = tmp_path / "images" / "delivery_area_1l"
    _pair(scene / "im0.png", scene / "im1.png")
    io.write_pfm(tmp_path / "gt" / "delivery_area_1l" / "disp0GT.pfm", np.full((H, W), 4.0, np.float32))
    ds = build_dataset("eth3d", tmp_path / "images", gt_root=tmp_path / "gt")
    assert float(ds[0]["disparity"][0, 0]) == 4.0
    with pytest.raises(LayoutError, match="mask0nocc"):
        build_dataset("eth3d", tmp_path / "images", gt_root=tmp_path / "gt", nonocc=True)
    mask = np.full((H, W), 255, np.uint8)
    mask[0] = 0
    cv2.imwrite(str(tmp_path / "gt" / "delivery_area_1l" / "mask0nocc.png"), mask)
    s = build_dataset("eth3d", tmp_path / "images", gt_root=tmp_path / "gt", nonocc=True)[0]
    assert not s["valid"][0].any() and s["valid"][1:].all()


def test_ris2017_and_stereomis(tmp_path):
    for k in (1, 2):
        base = tmp_path / "ris" / f"instrument_dataset_{k}"
        for f in range(2):
            _pair(base / "left_frames" / f"frame{f:03d}.png", base / "right_frames" / f"frame{f:03d}.png", f)
    ris = build_dataset("ris2017", tmp_path / "ris")
    assert len(ris) == 4 and ris.entries[2].name == "instrument_dataset_2/frame000" and "disparity" not in ris[0]
    with pytest.raises(LayoutError, match="instrument_dataset_K"):
        build_dataset("ris2017", tmp_path)
    seq = tmp_path / "mis" / "P2_1"
    _pair(seq / "left" / "000000.png", seq / "right" / "000000.png")
    mis = build_dataset("stereomis", tmp_path / "mis")
    assert len(mis) == 1 and mis[0]["sequence"] == "P2_1" and mis.entries[0].name == "P2_1/000000"
    with pytest.raises(LayoutError, match="stereomis-prepare"):
        build_dataset("stereomis", tmp_path / "ris")


def test_ris2017_video_frames_are_cropped_to_the_camera_image(tmp_path):
    # the release's 1920x1080 frames: the camera image is the 1280x1024 window at (320, 28)
    base = tmp_path / "instrument_dataset_1"
    frame = np.zeros((1080, 1920, 3), np.uint8)
    frame[28:1052, 320:1600] = 200
    frame[28, 320] = (255, 0, 0)  # the window's first pixel (RGB)
    for side in ("left_frames", "right_frames"):
        (base / side).mkdir(parents=True)
        cv2.imwrite(str(base / side / "frame000.png"), frame[..., ::-1])
    left = build_dataset("ris2017", tmp_path)[0]["left"]
    assert tuple(left.shape) == (3, 1024, 1280) and float(left[:, 1:, 1:].min()) > 0  # no black border left
    assert left[:, 0, 0].tolist() == [1.0, 0.0, 0.0]
    assert tuple(build_dataset("ris2017", tmp_path, crop=False)[0]["left"].shape) == (3, 1080, 1920)


def _folder_tree(root):
    for i in range(2):
        _pair(root / "left" / f"{i:03d}.png", root / "right" / f"{i:03d}.png", i)


def test_kitti2012_grayscale_benchmark_pair(tmp_path):
    # a tree with only the official grayscale pair image_0/image_1: calibration from P0/P1
    tr = tmp_path / "training"
    _pair(tr / "image_0" / "000000_10.png", tr / "image_1" / "000000_10.png")
    io.write_disparity_png(tr / "disp_occ" / "000000_10.png", np.full((H, W), 10.5), 256)
    row = "7.0e+02 0 6.0e+02 {} 0 7.0e+02 1.8e+02 0 0 0 1 0"
    (tr / "calib").mkdir()
    (tr / "calib" / "000000.txt").write_text(f"P0: {row.format(0)}\nP1: {row.format(-376.0)}\n"
                                             f"P2: {row.format(40.0)}\nP3: {row.format(-333.0)}\n")
    from stereomamba.data.layouts import detect_layout

    assert detect_layout(tmp_path) == "kitti2012"
    ds = build_dataset("kitti2012", tmp_path)
    assert ds.entries[0].left.parent.name == "image_0"
    assert ds[0]["calib"]["baseline"] == pytest.approx(376.0 / 700.0)  # P0/P1, not P2/P3
    # with the colour pair present too, colored_0/1 stay the default and P2/P3 give the baseline
    _pair(tr / "colored_0" / "000000_10.png", tr / "colored_1" / "000000_10.png")
    ds = build_dataset("kitti2012", tmp_path)
    assert ds.entries[0].left.parent.name == "colored_0"
    assert ds[0]["calib"]["baseline"] == pytest.approx(373.0 / 700.0)
    assert build_dataset("kitti2012", tmp_path, gray=True).entries[0].left.parent.name == "image_0"


def _kitti_tree(root, names):
    for i in range(2):
        _pair(root / "training" / names[0] / f"{i:06d}_10.png", root / "training" / names[1] / f"{i:06d}_10.png", i)
        io.write_disparity_png(root / "training" / names[2] / f"{i:06d}_10.png", np.full((H, W), 10.5), 256)


def _middlebury_tree(root):
    _pair(root / "Adirondack" / "im0.png", root / "Adirondack" / "im1.png")
    io.write_pfm(root / "Adirondack" / "disp0GT.pfm", np.full((H, W), 30.5, np.float32))
    _pair(root / "Cones" / "im2.png", root / "Cones" / "im6.png")
    cv2.imwrite(str(root / "Cones" / "disp2.png"), np.full((H, W), 40, np.uint8))  # 2003: x4


def _ris_tree(root):
    _pair(root / "instrument_dataset_1" / "left_frames" / "frame000.png",
          root / "instrument_dataset_1" / "right_frames" / "frame000.png")


def _stereomis_tree(root):
    _folder_tree(root / "P2_1")
    _folder_tree(root / "P2_2")


@pytest.mark.parametrize("expected,build,split", [
    ("sceneflow", _sceneflow_tree, "test"),
    ("scared", _scared_tree, "train"),
    ("kitti2015", lambda r: _kitti_tree(r, ("image_2", "image_3", "disp_occ_0")), None),
    ("kitti2012", lambda r: _kitti_tree(r, ("colored_0", "colored_1", "disp_occ")), None),
    ("kitti2015", lambda r: _kitti_tree(r, ("image_2", "image_3", "disp_occ_0")), "training"),
    ("ris2017", _ris_tree, None),
    ("folder", _folder_tree, None),
    ("stereomis", _stereomis_tree, None),
    ("middlebury", _middlebury_tree, None),
    ("middlebury", lambda r: _middlebury_tree(r / "Q"), "Q"),  # the split as a sub-folder
    ("middlebury", lambda r: _pair(r / "im0.png", r / "im1.png"), None),  # one scene as the root
])
def test_auto_recognises_each_layout_and_loads_what_the_named_one_loads(tmp_path, expected, build, split):
    from stereomamba.data.layouts import detect_layout

    build(tmp_path)
    assert detect_layout(tmp_path, split) == expected
    auto, named = build_dataset("auto", tmp_path, split=split), build_dataset(expected, tmp_path, split=split)
    assert [e.name for e in auto.entries] == [e.name for e in named.entries] and len(auto) > 0
    assert f"{expected} (recognised by 'auto')" in auto.description


def test_auto_names_every_layout_it_looked_for(tmp_path):
    (tmp_path / "notes").mkdir()
    _img(tmp_path / "notes" / "photo.png")
    with pytest.raises(LayoutError, match=r"could not recognise .*KITTI .*SCARED .*im0.png \+ im1.png"):
        build_dataset("auto", tmp_path)
    with pytest.raises(LayoutError, match="no sub-folder 'val'"):
        build_dataset("auto", tmp_path, split="val")


def test_kitti_train_and_val_hold_out_the_last_training_frames(tmp_path):
    tr = tmp_path / "training"
    for i in (0, 159, 160, 199):
        _pair(tr / "image_2" / f"{i:06d}_10.png", tr / "image_3" / f"{i:06d}_10.png", i)
        io.write_disparity_png(tr / "disp_occ_0" / f"{i:06d}_10.png", np.full((H, W), 10.5), 256)
    names = {split: [e.name for e in build_dataset("kitti2015", tmp_path, split=split).entries]
             for split in ("training", "train", "val")}
    assert names == {"training": ["000000_10", "000159_10", "000160_10", "000199_10"],
                     "train": ["000000_10", "000159_10"], "val": ["000160_10", "000199_10"]}
    with pytest.raises(ValueError, match="training, testing, train, val"):
        build_dataset("kitti2015", tmp_path, split="validation")


def test_files_a_layout_names_are_checked_when_the_dataset_is_built(tmp_path):
    _sceneflow_tree(tmp_path / "sf")
    with pytest.warns(UserWarning):
        write_sceneflow_lists(tmp_path / "sf", tmp_path / "lists", allow_incomplete=True)
    listed = tmp_path / "lists" / "sceneflow_cleanpass_test.txt"
    listed.write_text(listed.read_text() + "FlyingThings3D/frames_cleanpass/TEST/A/9999/left/0006.png "
                      "FlyingThings3D/frames_cleanpass/TEST/A/9999/right/0006.png "
                      "FlyingThings3D/disparity/TEST/A/9999/left/0006.pfm\n")  # a stale line
    with pytest.raises(LayoutError, match=r"3 file\(s\) its pairs name do not exist, e.g. .*9999/left/0006.png"):
        build_dataset("sceneflow", tmp_path / "sf", split="test", list_file=listed)
    # a keyframe with a frame's disparity missing: said when built, not at that frame
    _scared_tree(tmp_path / "scared")
    (tmp_path / "scared" / "test_data" / "dataset_8" / "keyframe_0" / "data" / "disparity" / "000001.png").unlink()
    with pytest.warns(UserWarning, match=r"1 of 30 frames have no ground-truth disparity \(e.g. dataset_8/keyframe_0/000001\)"):
        build_dataset("scared", tmp_path / "scared", split="test", datasets=[8, 9])
    # a gt_root that is not there is not "no ground truth"
    scene = tmp_path / "eth3d" / "delivery_area_1l"
    _pair(scene / "im0.png", scene / "im1.png")
    with pytest.raises(LayoutError, match="ETH3D ground truth"):
        build_dataset("eth3d", tmp_path / "eth3d", gt_root=tmp_path / "no_such_gt")


def test_sceneflow_lists_are_written_only_when_every_split_is_there(tmp_path, capsys):
    import shutil

    from stereomamba.cli.main import main

    _sceneflow_tree(tmp_path / "sf")
    shutil.rmtree(tmp_path / "sf" / "FlyingThings3D" / "frames_cleanpass" / "TEST")
    with pytest.raises(LayoutError, match="TEST"), pytest.warns(UserWarning):
        write_sceneflow_lists(tmp_path / "sf", tmp_path / "lists", allow_incomplete=True)
    assert not (tmp_path / "lists").exists()
    _sceneflow_tree(tmp_path / "sf2")
    # counts other than the paper's 35,454 / 4,370 (an incomplete download) write nothing unless forced
    with pytest.warns(UserWarning):
        assert main(["data", "sceneflow-lists", str(tmp_path / "sf2"), "--out", str(tmp_path / "l2")]) == 1
    assert "found train 6 (the paper's split has 35454), test 2" in capsys.readouterr().err
    assert not (tmp_path / "l2").exists()
    # --force into the package's own folder would serve that copy's lists to every later run
    assert main(["data", "sceneflow-lists", str(tmp_path / "sf2"), "--force"]) == 1
    assert "--force needs --out DIR" in capsys.readouterr().err
    with pytest.warns(UserWarning):
        assert main(["data", "sceneflow-lists", str(tmp_path / "sf2"), "--out", str(tmp_path / "l2"), "--force"]) == 0
    assert "train: 6 pairs (the paper has 35454) = FlyingThings3D 3 + Monkaa 2 + Driving 1" in capsys.readouterr().out
    # a merged root must have the disparity folder of every frames folder
    merged = _merge_sceneflow(tmp_path / "sf2", tmp_path / "merged")
    shutil.rmtree(merged / "disparity" / "TRAIN")
    with pytest.raises(LayoutError, match=r"disparity/TRAIN/ beside frames_cleanpass/TRAIN/"):
        build_dataset("sceneflow", merged, split="train")


def test_unknown_options_and_a_root_for_synthetic_data_are_refused_by_name(tmp_path):
    _middlebury_tree(tmp_path / "mb")
    with pytest.raises(ValueError, match=r"dataset 'middlebury' has no option nonoc; its options are factor, nonocc"):
        build_dataset("middlebury", tmp_path / "mb", nonoc=True)  # a typo would score every pixel
    _stereomis_tree(tmp_path / "mis")  # its options reach the folder layout of each sequence
    assert len(build_dataset("stereomis", tmp_path / "mis", disparity_scale=256)) > 0
    with pytest.raises(ValueError, match="has no option scale"):
        build_dataset("stereomis", tmp_path / "mis", scale=2)
    with pytest.raises(ValueError, match=r"'synthetic' is generated, it reads no folder: drop --root"):
        build_dataset("synthetic", tmp_path / "mb", length=1)
    with pytest.raises(ValueError, match="has no option lenght"):
        build_dataset("synthetic", lenght=2)
    with pytest.raises(ValueError, match="length must be an integer >= 1, got 1.5"):
        build_dataset("synthetic", length=1.5)
    with pytest.raises(ValueError, match="max_disp must be a finite number, got 'abc'"):
        build_dataset("synthetic", max_disp="abc")


def test_a_middlebury_scene_missing_a_view_is_refused_not_dropped(tmp_path):
    _middlebury_tree(tmp_path / "trainingQ")
    moto = tmp_path / "trainingQ" / "Motorcycle"
    _pair(moto / "im0.png", moto / "im1.png")
    io.write_pfm(moto / "disp0GT.pfm", np.full((H, W), 3.0, np.float32))
    (moto / "im1.png").unlink()
    with pytest.raises(LayoutError, match=r"Motorcycle: has im0.png but no im1.png"):
        build_dataset("middlebury", tmp_path, split="trainingQ")
    # a folder that is no scene (no calib.txt, no disp*) with a lone view is only warned about
    (moto / "disp0GT.pfm").unlink()
    _img(tmp_path / "trainingQ" / "results" / "im0.png")
    with pytest.warns(UserWarning, match=r"results: has im0.png but no im1.png.*not read as a scene"):
        assert len(build_dataset("middlebury", tmp_path, split="trainingQ")) == 2
    # a MiddEval3-like root: the error names the sub-folders that hold scenes
    (moto / "im0.png").unlink()
    (tmp_path / "trainingQ" / "results" / "im0.png").unlink()
    with pytest.raises(LayoutError, match=r"sub-folders trainingQ hold scenes: pick one with --split trainingQ"):
        build_dataset("middlebury", tmp_path)


def test_eth3d_finds_its_gt_folder_beside_the_scenes(tmp_path, monkeypatch):
    scene = tmp_path / "two_view_training" / "delivery_area_1l"
    _pair(scene / "im0.png", scene / "im1.png")
    io.write_pfm(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "disp0GT.pfm", np.full((H, W), 4.0, np.float32))
    assert float(build_dataset("eth3d", tmp_path / "two_view_training")[0]["disparity"][0, 0]) == 4.0
    assert float(build_dataset("eth3d", tmp_path, split="two_view_training")[0]["disparity"][0, 0]) == 4.0
    # 'auto' sees Middlebury-like scenes; a gt_root makes them ETH3D's
    auto = build_dataset("auto", tmp_path / "two_view_training", gt_root=tmp_path / "two_view_training_gt")
    assert auto.description.startswith("eth3d") and float(auto[0]["disparity"][0, 0]) == 4.0
    auto = build_dataset("auto", tmp_path / "two_view_training")  # and so does the folder beside them
    assert auto.description.startswith("eth3d") and float(auto[0]["disparity"][0, 0]) == 4.0
    monkeypatch.chdir(tmp_path / "two_view_training")  # also from inside the scenes' folder
    assert float(build_dataset("eth3d", ".")[0]["disparity"][0, 0]) == 4.0
    # a ground-truth folder without any scene's disp0GT.pfm is the wrong folder, not "no GT"
    (tmp_path / "elsewhere" / "delivery_area_1l").mkdir(parents=True)
    with pytest.raises(LayoutError, match=r"elsewhere holds no <scene>/disp0GT.pfm for any of the 1 scene"):
        build_dataset("eth3d", tmp_path / "two_view_training", gt_root=tmp_path / "elsewhere")


def test_scared_datasets_and_stereomis_sequences_accept_one_name_or_several(tmp_path):
    _scared_tree(tmp_path / "scared")
    for given in (8, "8", "dataset_8", [8], np.int64(8), range(8, 9), np.array([8])):
        ds = build_dataset("scared", tmp_path / "scared", split="test", datasets=given)
        assert {e.extra["dataset"] for e in ds.entries} == {8}, given
    assert len(build_dataset("scared", tmp_path / "scared", split="test", datasets="8,9")) == 30
    with pytest.raises(ValueError, match="'x' is not a dataset number"):
        build_dataset("scared", tmp_path / "scared", split="test", datasets="x")
    with pytest.raises(LayoutError, match=r"no dataset 90 under .*test_data.*found: 8, 9"):
        build_dataset("scared", tmp_path / "scared", split="test", datasets="8,90")  # a typo, not a smaller set
    _stereomis_tree(tmp_path / "mis")
    assert {e.extra["sequence"] for e in build_dataset("stereomis", tmp_path / "mis", sequences="P2_1").entries} == {"P2_1"}
    assert len(build_dataset("stereomis", tmp_path / "mis", sequences="P2_1,P2_2")) == 4
    with pytest.raises(LayoutError, match=r"no prepared StereoMIS sequence P1 under .*found: P2_1, P2_2"):
        build_dataset("stereomis", tmp_path / "mis", sequences=["P1", "P2_1"])


def test_a_kitti_split_folder_as_root_is_not_read_as_the_other_split(tmp_path, monkeypatch):
    _kitti_tree(tmp_path, ("image_2", "image_3", "disp_occ_0"))
    with pytest.raises(LayoutError, match=r"is KITTI 2015's training/ folder, but split 'testing' reads testing/"):
        build_dataset("kitti2015", tmp_path / "training", split="testing")
    assert len(build_dataset("kitti2015", tmp_path / "training", split="train")) == 2
    monkeypatch.chdir(tmp_path / "training")  # the folder's name also counts when given as '.'
    with pytest.raises(LayoutError, match="training/ folder, but split 'test' reads testing/"):
        build_dataset("kitti2015", ".", split="test")
    # a copy of testing/ given without a split is read as testing (no GT needed)
    for i in range(2):
        _pair(tmp_path / "testing" / "image_2" / f"{i:06d}_10.png", tmp_path / "testing" / "image_3" / f"{i:06d}_10.png")
    ds = build_dataset("kitti2015", tmp_path / "testing")
    assert len(ds) == 2 and "disparity" not in ds[0]


def test_a_packaged_sceneflow_list_of_another_size_than_the_papers_is_warned_about(tmp_path, monkeypatch):
    from stereomamba.data import layouts

    _sceneflow_tree(tmp_path / "sf")
    with pytest.warns(UserWarning):
        write_sceneflow_lists(tmp_path / "sf", tmp_path / "lists", allow_incomplete=True)
    monkeypatch.setattr(layouts, "packaged_list", lambda name: tmp_path / "lists" / name)
    with pytest.warns(UserWarning, match=r"packaged SceneFlow list .* has 2 pairs, the paper's test split 4370"):
        assert len(build_dataset("sceneflow", tmp_path / "sf", split="test")) == 2
