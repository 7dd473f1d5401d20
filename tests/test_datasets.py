"""Dataset readers on synthetic layouts (tmp_path) and on the shared real data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo_unc.data.datasets import open_dataset, read_gt_file
from stereo_unc.errors import (
    DatasetError,
    InputNotFoundError,
    InvalidInputError,
    OptionError,
    SizeMismatchError,
)

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "data" / "real"
REAL_DEV = SHARED / "data" / "real-dev"


def write_pfm(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = arr.shape
    path.write_bytes(f"Pf\n{w} {h}\n-1.0\n".encode() + np.ascontiguousarray(arr[::-1], "<f4").tobytes())


def write_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr)


def rgb(h: int = 4, w: int = 6) -> np.ndarray:
    return np.full((h, w, 3), 100, np.uint8)


def make_kitti2015(root: Path, frames: int = 2, noc: bool = True, obj: bool = True) -> None:
    t = root / "training"
    for i in range(frames):
        f = f"{i:06d}_10.png"
        write_png(t / "image_2" / f, rgb())
        write_png(t / "image_3" / f, rgb())
        d = np.zeros((4, 6), np.uint16)
        d[1:, 1:] = 256 * (10 + i)
        write_png(t / "disp_occ_0" / f, d)
        if noc:
            dn = d.copy()
            dn[3] = 0
            write_png(t / "disp_noc_0" / f, dn)
        if obj:
            om = np.zeros((4, 6), np.uint8)
            om[:, 3:] = 2
            write_png(t / "obj_map" / f, om)


def test_kitti2015_all_parts(tmp_path: Path) -> None:
    make_kitti2015(tmp_path)
    s = open_dataset("kitti2015", tmp_path)
    assert [x.name for x in s] == ["000000_10", "000001_10"]
    x = s[1]
    assert x.parts == {"gt", "noc", "obj_map"} and x.notes == []
    assert x.gt.dtype == np.float32 and np.isinf(x.gt[0]).all() and x.gt[1, 1] == 11.0
    assert x.masks["fg"][:, 3:].all() and not x.masks["fg"][:, :3].any()
    assert x.masks["nonocc"].sum() == 2 * 5
    noc = x.gt_masked("nonocc")
    assert np.isfinite(noc).sum() == 10 and noc[1, 1] == 11.0
    assert x.left.shape == (4, 6, 3) and x.left_path.parent.name == "image_2"


def test_kitti2015_optional_parts_absent_are_notes_not_errors(tmp_path: Path) -> None:
    make_kitti2015(tmp_path, frames=1, noc=False, obj=False)
    x = open_dataset("kitti2015", tmp_path)[0]
    assert x.parts == {"gt"} and x.masks == {} and x.gt_masked("nonocc") is None
    assert any("noc" in n for n in x.notes) and any("obj_map" in n for n in x.notes)


def test_kitti2012_layout(tmp_path: Path) -> None:
    t = tmp_path / "training"
    write_png(t / "colored_0" / "000000_10.png", rgb())
    write_png(t / "colored_1" / "000000_10.png", rgb())
    write_png(t / "disp_occ" / "000000_10.png", np.full((4, 6), 512, np.uint16))
    write_png(t / "disp_noc" / "000000_10.png", np.full((4, 6), 512, np.uint16))
    x = open_dataset("kitti2012", tmp_path)[0]
    assert x.parts == {"gt", "noc"} and float(x.gt[0, 0]) == 2.0 and x.meta["dataset"] == "kitti2012"


def test_missing_or_mislaid_roots_name_the_expected_directory(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=str(tmp_path / "nope")):
        open_dataset("kitti2015", tmp_path / "nope")
    with pytest.raises(DatasetError, match=str(tmp_path / "training")):
        open_dataset("kitti2015", tmp_path)
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(DatasetError, match="image_3"):
        open_dataset("kitti2015", tmp_path)
    with pytest.raises(DatasetError, match="trainingH"):
        open_dataset("middlebury2014", tmp_path, resolution="H")
    with pytest.raises(DatasetError, match="two_view_training"):
        open_dataset("eth3d", tmp_path)
    with pytest.raises(DatasetError, match="frames_finalpass"):
        open_dataset("sceneflow", tmp_path, pass_="final")
    with pytest.raises(OptionError):
        open_dataset("kitti2016", tmp_path)
    with pytest.raises(OptionError):
        open_dataset("middlebury2014", tmp_path, resolution="X")
    with pytest.raises(OptionError):
        open_dataset("kitti2015", tmp_path, resolution="Q")


def make_middlebury(root: Path, res: str, scene: str, gt: bool = True, mask: bool = True) -> None:
    d = root / f"training{res}" / scene
    write_png(d / "im0.png", rgb())
    write_png(d / "im1.png", rgb())
    (d / "calib.txt").write_text(
        "cam0=[100 0 3; 0 100 2; 0 0 1]\ncam1=[100 0 3; 0 100 2; 0 0 1]\ndoffs=0\nbaseline=100\n"
        "width=6\nheight=4\nndisp=32\nisint=0\nvmin=1\nvmax=30\ndyavg=0\ndymax=0\n"
    )
    if gt:
        g = np.full((4, 6), 7.5, np.float32)
        g[0, 0] = np.inf
        write_pfm(d / "disp0GT.pfm", g)
    if mask:
        m = np.full((4, 6), 255, np.uint8)
        m[1] = 128
        m[0, 0] = 0
        write_png(d / "mask0nocc.png", m)


def test_middlebury_layout_resolution_masks_calib(tmp_path: Path) -> None:
    make_middlebury(tmp_path, "H", "Adirondack")
    make_middlebury(tmp_path, "H", "Teddy", mask=False)
    make_middlebury(tmp_path, "Q", "Teddy")
    s = open_dataset("middlebury2014", tmp_path, resolution="h")
    assert [x.name for x in s] == ["Adirondack", "Teddy"]
    a, t = s
    assert a.meta["resolution"] == "H" and a.calib.ndisp == 32
    assert a.gt[0, 1] == 7.5 and np.isinf(a.gt[0, 0])
    assert a.masks["nonocc"].sum() == 24 - 6 - 1 and a.masks["occluded"].sum() == 6
    assert not a.masks["valid"][0, 0]
    assert t.parts == {"gt", "calib"} and "nonocc" not in t.masks and t.notes
    assert len(open_dataset("middlebury2014", tmp_path)) == 1  # default Q


def test_eth3d_layout_with_missing_gt_parts(tmp_path: Path) -> None:
    for scene in ("delivery_area_1l", "electro_1l"):
        d = tmp_path / "two_view_training" / scene
        write_png(d / "im0.png", rgb()[:, :, 0])
        write_png(d / "im1.png", rgb()[:, :, 0])
    gd = tmp_path / "two_view_training_gt" / "delivery_area_1l"
    write_pfm(gd / "disp0GT.pfm", np.ones((4, 6), np.float32))
    write_png(gd / "mask0nocc.png", np.full((4, 6), 255, np.uint8))
    a, b = open_dataset("eth3d", tmp_path)
    assert a.parts == {"gt", "mask"} and a.masks["nonocc"].all() and a.left.shape == (4, 6, 3)
    assert b.parts == set() and b.gt is None and b.masks == {} and len(b.notes) == 2


def test_sceneflow_layout_and_lt192_mask(tmp_path: Path) -> None:
    for p in ("cleanpass", "finalpass"):
        for side in ("left", "right"):
            seq = tmp_path / "FlyingThings3D" / f"frames_{p}" / "TEST" / "B" / "0003"
            write_png(seq / side / "0007.png", rgb())
    g = np.array([[10, 191.9, 192, 250, 0, 5]] * 4, np.float32)
    write_pfm(tmp_path / "FlyingThings3D" / "disparity" / "TEST" / "B" / "0003" / "left" / "0007.pfm", g)
    s = open_dataset("sceneflow", tmp_path, pass_="final")  # parent of FlyingThings3D accepted
    assert len(s) == 1 and s[0].name == "B/0003/0007" and "finalpass" in str(s[0].left_path)
    assert s[0].masks["lt192"][0].tolist() == [True, True, False, False, True, True]
    assert open_dataset("sceneflow", tmp_path / "FlyingThings3D")[0].meta["pass"] == "clean"


def test_generic_globs_and_gt_formats(tmp_path: Path) -> None:
    for i in range(2):
        write_png(tmp_path / "l" / f"{i}.png", rgb())
        write_png(tmp_path / "r" / f"{i}.png", rgb())
    write_pfm(tmp_path / "g" / "0.pfm", np.full((4, 6), 3.25, np.float32))
    k = np.full((4, 6), 3 * 256 + 64, np.uint16)
    k[0, 0] = 0
    write_png(tmp_path / "g" / "1.png", k)
    s = open_dataset("generic", tmp_path, left="l/*.png", right="r/*.png", gt="g/*")
    assert [x.name for x in s] == ["0", "1"]
    assert s[0].gt[0, 0] == 3.25 and s[1].gt[1, 1] == 3.25 and np.isinf(s[1].gt[0, 0])
    mb = np.full((4, 6), 40, np.uint8)
    mb[0, 0] = 0
    write_png(tmp_path / "mb.png", mb)
    d = read_gt_file(tmp_path / "mb.png", scale=4)
    assert d[1, 1] == 10.0 and np.isinf(d[0, 0])
    with pytest.raises(OptionError):
        read_gt_file(tmp_path / "mb.png")
    with pytest.raises(SizeMismatchError):
        open_dataset("generic", tmp_path, left="l/*.png", right="r/0.png")
    with pytest.raises(DatasetError, match="matches no file"):
        open_dataset("generic", tmp_path, left="x/*.png", right="r/*.png")
    with pytest.raises(OptionError):
        open_dataset("generic", tmp_path, left="l/*.png")


def test_loading_is_lazy(tmp_path: Path) -> None:
    make_middlebury(tmp_path, "Q", "Broken")
    (tmp_path / "trainingQ" / "Broken" / "disp0GT.pfm").write_bytes(b"not a pfm")
    (tmp_path / "trainingQ" / "Broken" / "im0.png").unlink()
    make_middlebury(tmp_path, "Q", "Broken2")
    (tmp_path / "trainingQ" / "Broken2" / "disp0GT.pfm").write_bytes(b"not a pfm")
    (x,) = open_dataset("middlebury2014", tmp_path)  # listing reads nothing
    with pytest.raises(InvalidInputError):
        _ = x.gt
    (tmp_path / "trainingQ" / "Broken2" / "im1.png").unlink()
    with pytest.raises(DatasetError, match="im1.png"):
        open_dataset("middlebury2014", tmp_path)
    make_kitti2015(tmp_path / "k", frames=1)
    y = open_dataset("kitti2015", tmp_path / "k")[0]
    y.left_path.unlink()
    with pytest.raises(InputNotFoundError):
        _ = y.left


def test_kitti_noc_only_layout_uses_noc_as_gt(tmp_path: Path) -> None:
    make_kitti2015(tmp_path, frames=2, obj=False)
    for f in (tmp_path / "training" / "disp_occ_0").iterdir():
        f.unlink()
    (tmp_path / "training" / "disp_occ_0").rmdir()
    s = open_dataset("kitti2015", tmp_path)
    assert [x.name for x in s] == ["000000_10", "000001_10"]
    x = s[1]
    assert x.parts == {"gt", "noc"} and x.meta["gt"] == "noc" and x.gt_path.parent.name == "disp_noc_0"
    assert np.isfinite(x.gt).sum() == 10 and np.isinf(x.gt[3]).all() and x.gt[1, 1] == 11.0
    np.testing.assert_array_equal(x.masks["nonocc"], np.isfinite(x.gt))
    np.testing.assert_array_equal(x.gt_masked("nonocc"), x.gt)
    assert any("disp_occ_0 absent: GT is the non-occluded disp_noc_0" in n for n in x.notes)
    assert any("noc figures" in n for n in x.notes) and any("obj_map" in n for n in x.notes)
    from stereo_unc.evaluation.evaluate import DisparityScorer

    sc = DisparityScorer("kitti2015")
    sc.add(x, np.full(x.gt.shape, 11.0, np.float32), x.name)
    rep = sc.report()
    assert rep["all"]["pixels"] == rep["noc"]["pixels"] == 10 and rep["all"]["EPE"] == rep["noc"]["EPE"] == 0.0
    assert any("all-pixel metrics are the devkit's noc figures" in n for n in rep["notes"])
    make_kitti2015(tmp_path / "full", frames=1)
    assert open_dataset("kitti2015", tmp_path / "full")[0].meta["gt"] == "occ"
    # KITTI 2012 the same way
    t = tmp_path / "k12" / "training"
    write_png(t / "colored_0" / "000000_10.png", rgb())
    write_png(t / "colored_1" / "000000_10.png", rgb())
    write_png(t / "disp_noc" / "000000_10.png", np.full((4, 6), 768, np.uint16))
    y = open_dataset("kitti2012", tmp_path / "k12")[0]
    assert y.parts == {"gt", "noc"} and y.meta["gt"] == "noc" and float(y.gt[0, 0]) == 3.0


def test_kitti_without_any_gt_folder_names_disp_occ(tmp_path: Path) -> None:
    make_kitti2015(tmp_path, frames=1, noc=False, obj=False)
    for f in (tmp_path / "training" / "disp_occ_0").iterdir():
        f.unlink()
    (tmp_path / "training" / "disp_occ_0").rmdir()
    with pytest.raises(DatasetError, match="disp_occ_0.*does not exist") as e:
        open_dataset("kitti2015", tmp_path)
    assert "disp_noc_0" in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "training" / "disp_noc_0").mkdir()
    with pytest.raises(DatasetError, match="no \\*_10.png ground-truth files in .*disp_noc_0"):
        open_dataset("kitti2015", tmp_path)


def make_mb0506(root: Path, scene: str, value: int = 30, gt: bool = True, w: int = 6) -> None:
    d = root / scene
    write_png(d / "view1.png", rgb(4, w))
    write_png(d / "view5.png", rgb(4, w))
    if gt:
        g = np.full((4, w), value, np.uint8)
        g[0, 0] = 0
        write_png(d / "disp1.png", g)


@pytest.mark.parametrize("year", [2005, 2006])
def test_middlebury_2005_2006_layout_and_resolutions(tmp_path: Path, year: int) -> None:
    make_mb0506(tmp_path, "Aloe")
    make_mb0506(tmp_path, "Baby1", gt=False)
    (tmp_path / "notes.txt").write_text("not a scene")
    (tmp_path / "empty").mkdir()
    name = f"middlebury{year}"
    a, b = open_dataset(name, tmp_path)  # default: third size
    assert a.name == "Aloe" and a.left_path.name == "view1.png" and a.right_path.name == "view5.png"
    assert a.meta == {"dataset": name, "resolution": "third", "gt_scale": 3, "scene": "Aloe", "disp_bound": 85.0}
    assert a.parts == {"gt"} and a.gt.dtype == np.float32 and a.gt[1, 1] == 10.0 and np.isinf(a.gt[0, 0])
    assert a.masks == {} and a.left.shape == (4, 6, 3)
    assert b.parts == set() and b.gt is None and b.notes == ["disp1.png absent: no disparity metrics"]
    assert open_dataset(name, tmp_path, resolution="HALF")[0].gt[1, 1] == 15.0
    assert open_dataset(name, tmp_path, resolution="full")[0].gt[1, 1] == 30.0
    with pytest.raises(OptionError, match="third, half or full"):
        open_dataset(name, tmp_path, resolution="Q")
    with pytest.raises(OptionError, match="gt_scale"):
        open_dataset(name, tmp_path, gt_scale=3)


def test_middlebury_2006_refuses_a_resolution_its_width_does_not_fit(tmp_path: Path) -> None:
    make_mb0506(tmp_path, "Wide", w=440)  # a third-size width (full size is 1240..1396 px)
    assert open_dataset("middlebury2006", tmp_path)[0].gt[1, 1] == 10.0
    x = open_dataset("middlebury2006", tmp_path, resolution="full")[0]  # listing reads nothing
    with pytest.raises(DatasetError, match="440 px wide, a third-size scene; --resolution full does not fit"):
        _ = x.gt


def test_middlebury_2005_2006_bad_layouts(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=f"no <Scene>/view1.png under {tmp_path}"):
        open_dataset("middlebury2006", tmp_path)
    make_mb0506(tmp_path, "Aloe")
    (tmp_path / "Aloe" / "view5.png").unlink()
    with pytest.raises(DatasetError, match="Aloe has view1.png but no view5.png"):
        open_dataset("middlebury2005", tmp_path)
    with pytest.raises(DatasetError, match=str(tmp_path / "nope")):
        open_dataset("middlebury2006", tmp_path / "nope")
    with pytest.raises(OptionError, match="needs --root"):
        open_dataset("middlebury2006", None)


def make_mb0103(root: Path, scene: str, ext: str = "ppm", value: int = 80, gt: bool = True) -> None:
    d = root / scene
    write_png(d / f"im2.{ext}", rgb())
    write_png(d / f"im6.{ext}", rgb())
    if gt:
        g = np.full((4, 6), value, np.uint8)
        g[0, 0] = 0
        write_png(d / f"disp2.{'pgm' if ext == 'ppm' else 'png'}", g)


def test_middlebury_2001_2003_ppm_pgm_and_png(tmp_path: Path) -> None:
    make_mb0103(tmp_path, "Venus", "ppm", 80)
    make_mb0103(tmp_path, "Sawtooth", "png", 40)
    make_mb0103(tmp_path, "Bull", "ppm", gt=False)
    bull, saw, venus = open_dataset("middlebury2001", tmp_path)
    assert venus.left_path.name == "im2.ppm" and venus.right_path.name == "im6.ppm"
    assert venus.gt_path.name == "disp2.pgm" and venus.meta["gt_scale"] == 8.0
    assert venus.gt[1, 1] == 10.0 and np.isinf(venus.gt[0, 0]) and venus.left.shape == (4, 6, 3)
    assert saw.gt_path.name == "disp2.png" and saw.gt[1, 1] == 5.0
    assert bull.gt is None and bull.parts == set() and "absent" in bull.notes[0]
    teddy = open_dataset("middlebury2003", tmp_path)[2]
    assert teddy.meta == {"dataset": "middlebury2003", "gt_scale": 4.0, "scene": "Venus", "disp_bound": 63.75}
    assert teddy.gt[1, 1] == 20.0
    assert open_dataset("middlebury2003", tmp_path, gt_scale=1)[2].gt[1, 1] == 80.0
    make_mb0103(tmp_path, "Venus", "png", 16)  # both forms in one scene: the PPM / PGM files win
    assert open_dataset("middlebury2001", tmp_path)[2].gt_path.name == "disp2.pgm"


def test_middlebury_2001_2003_bad_layouts(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no <Scene>/im2.ppm or <Scene>/im2.png under"):
        open_dataset("middlebury2001", tmp_path)
    make_mb0103(tmp_path, "Cones", "png")
    (tmp_path / "Cones" / "im6.png").unlink()
    with pytest.raises(DatasetError, match="Cones has im2.png but no im6.ppm or im6.png"):
        open_dataset("middlebury2003", tmp_path)
    make_mb0103(tmp_path, "Cones", "png")
    with pytest.raises(OptionError, match="must be > 0"):
        open_dataset("middlebury2003", tmp_path, gt_scale=0)
    with pytest.raises(OptionError, match="resolution"):
        open_dataset("middlebury2003", tmp_path, resolution="Q")


def test_generic_gt_invalid_value(tmp_path: Path) -> None:
    write_png(tmp_path / "l" / "0.png", rgb())
    write_png(tmp_path / "r" / "0.png", rgb())
    g = np.full((4, 6), 2.5, np.float32)
    g[0, :2] = 0.0
    g[1, 0] = np.nan
    write_pfm(tmp_path / "g" / "0.pfm", g)
    plain = open_dataset("generic", tmp_path, left="l/*.png", right="r/*.png", gt="g/*.pfm")[0].gt
    assert plain[0, 0] == 0.0 and np.isinf(plain[1, 0]) and np.isfinite(plain).sum() == 23
    x = open_dataset("generic", tmp_path, left="l/*.png", right="r/*.png", gt="g/*.pfm", gt_invalid=0)[0]
    assert np.isinf(x.gt[0, :2]).all() and np.isfinite(x.gt).sum() == 21 and x.gt[2, 2] == 2.5
    d = read_gt_file(tmp_path / "g" / "0.pfm", invalid=2.5)
    assert np.isfinite(d).sum() == 2
    mb = np.full((4, 6), 40, np.uint8)
    write_png(tmp_path / "mb.pgm", mb)
    assert read_gt_file(tmp_path / "mb.pgm", scale=8)[0, 0] == 5.0  # 8-bit PGM read as Middlebury GT
    with pytest.raises(OptionError, match="gt_invalid"):
        open_dataset("generic", tmp_path, left="l/*.png", right="r/*.png", gt="g/*.pfm", gt_invalid=float("nan"))
    with pytest.raises(OptionError, match="gt_scale"):
        open_dataset("generic", tmp_path, left="l/*.png", right="r/*.png", gt="g/*.pfm", gt_scale=-1)


def test_eval_on_middlebury_2006_layout_and_its_errors(tmp_path: Path, cli) -> None:
    """The new layouts through ``stereo-unc eval``: --resolution reaches the reader, MiddEval3-style metrics,
    one-line errors."""
    import json

    run = cli
    rng = np.random.default_rng(0)
    d = 5
    for scene in ("Aloe", "Baby1"):
        tex = cv2.GaussianBlur(rng.integers(0, 256, (48, 96 + d, 3), dtype=np.uint8), (3, 3), 0)
        write_png(tmp_path / scene / "view1.png", tex[:, :96])
        write_png(tmp_path / scene / "view5.png", tex[:, d:])
        g = np.full((48, 96), 2 * d, np.uint8)  # half size: value / 2
        g[:, :d] = 0
        write_png(tmp_path / scene / "disp1.png", g)
    base = ["eval", "--dataset", "middlebury2006", "--root", str(tmp_path), "--weights", "sgbm", "--max-disp", "16"]
    code, out, err = run([*base, "--resolution", "half", "--json", "-"])
    assert code == 0, err
    res = json.loads(out)
    agg = res["aggregate"]["disparity"]
    assert res["dataset"] == "middlebury2006" and agg["images"] == 2 and "nonocc" not in agg
    assert agg["all"]["avgerr"] < 1.0 and agg["all"]["bad-3"] < 10.0  # GT read at scale 2: SGBM finds d = 5
    assert "Middlebury 2006" in res["protocol"][0]
    code, out, err = run(base)  # default third: GT 10 / 3 px, so SGBM's 5 px are off by 1.7 px
    assert code == 0, err
    assert "middlebury2006: sgbm" in out and "bad-0.5" in out and "avgerr" in out
    code, _, err = run([*base, "--resolution", "Q"])
    assert code == 2 and "third, half or full" in err and len(err.strip().splitlines()) == 1
    code, _, err = run([*base[:4], str(tmp_path / "nope"), *base[5:]])
    assert code == 9 and str(tmp_path / "nope") in err and len(err.strip().splitlines()) == 1
    code, _, err = run(["eval", "--dataset", "middlebury2001", "--root", str(tmp_path), "--weights", "sgbm"])
    assert code == 9 and "im2.ppm" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(["eval", "--dataset", "middlebury2003", "--root", str(tmp_path), "--resolution", "half"])
    assert code == 2 and "--resolution" in err


# ------------------------------------------------------------------------------------------ shared real data


def _need(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"shared real data not available at {path}")


def test_real_kitti2015() -> None:
    _need(REAL / "kitti2015" / "training")
    (x,) = open_dataset("kitti2015", REAL / "kitti2015")
    raw = cv2.imread(str(REAL / "kitti2015/training/disp_occ_0/000046_10.png"), cv2.IMREAD_UNCHANGED)
    assert x.gt.shape == raw.shape == (375, 1242) and x.left.shape == (375, 1242, 3)
    np.testing.assert_array_equal(np.isfinite(x.gt), raw > 0)
    np.testing.assert_array_equal(x.gt[raw > 0], raw[raw > 0] / 256.0)
    assert "noc" not in x.parts and "obj_map" not in x.parts and len(x.notes) == 2


def test_real_middlebury_trainingQ_motorcycle() -> None:
    _need(REAL / "middlebury2014" / "trainingQ")
    (x,) = open_dataset("middlebury2014", REAL / "middlebury2014", resolution="Q")
    g = x.gt
    fin = g[np.isfinite(g)]
    assert g.shape == (497, 741) and fin.min() == pytest.approx(9.18, abs=0.01)
    assert fin.max() == pytest.approx(62.88, abs=0.01)
    assert x.calib.ndisp == 70 and x.parts == {"gt", "mask", "calib"}
    m = x.masks
    assert m["nonocc"].shape == g.shape and not (m["nonocc"] & ~np.isfinite(g)).any()
    np.testing.assert_array_equal(m["valid"], np.isfinite(g))


def test_real_sceneflow() -> None:
    _need(REAL / "sceneflow" / "FlyingThings3D")
    (x,) = open_dataset("sceneflow", REAL / "sceneflow" / "FlyingThings3D", pass_="clean")
    g = x.gt
    assert x.name == "A/0000/0006" and g.shape == (540, 960) and np.isfinite(g).all() and (g > 0).all()
    assert x.masks["lt192"].all() and x.left.shape == (540, 960, 3)
    with pytest.raises(DatasetError, match="frames_finalpass"):
        open_dataset("sceneflow", REAL / "sceneflow", pass_="final")


def test_real_dev_kitti2015_noc_only() -> None:
    _need(REAL_DEV / "kitti2015" / "training")
    s = open_dataset("kitti2015", REAL_DEV / "kitti2015")
    assert len(s) == 31 and s[0].name == "000002_10" and s[-1].name == "000146_10"
    x = s[0]
    raw = cv2.imread(str(REAL_DEV / "kitti2015/training/disp_noc_0/000002_10.png"), cv2.IMREAD_UNCHANGED)
    assert x.parts == {"gt", "noc"} and x.meta["gt"] == "noc" and x.gt.shape == raw.shape == (375, 1242)
    np.testing.assert_array_equal(np.isfinite(x.gt), raw > 0)
    np.testing.assert_array_equal(x.gt[raw > 0], raw[raw > 0] / 256.0)
    np.testing.assert_array_equal(x.gt_masked("nonocc"), x.gt)
    assert any("noc figures" in n for n in x.notes) and x.left.shape == (375, 1242, 3)


@pytest.mark.parametrize("year,n,first", [(2006, 14, "Aloe"), (2005, 3, "Books")])
def test_real_dev_middlebury_2005_2006(year: int, n: int, first: str) -> None:
    root = REAL_DEV / f"middlebury{year}"
    _need(root)
    s = open_dataset(f"middlebury{year}", root)
    assert len(s) == n and s[0].name == first and all(x.parts == {"gt"} for x in s)
    x = s[0]
    raw = cv2.imread(str(root / first / "disp1.png"), cv2.IMREAD_UNCHANGED)
    g = x.gt
    assert raw.dtype == np.uint8 and g.shape == raw.shape == x.left.shape[:2]
    np.testing.assert_array_equal(np.isfinite(g), raw > 0)
    np.testing.assert_allclose(g[raw > 0], raw[raw > 0] / 3.0, rtol=1e-6)
    assert 0 < g[np.isfinite(g)].max() <= 85.0  # third size: about 0..80 px
    with pytest.raises(DatasetError, match="third-size scene"):
        _ = open_dataset(f"middlebury{year}", root, resolution="full")[0].gt
