"""Calibration: a rendered known homography and a known lens distortion are recovered.

Tolerances: the homography maps held-out points across the image within 0.1 mm of the truth
(median 0.03 mm) from 11 pairs noisy by 0.02 mm; the lens model undistorts points over
the part of the image its boards covered within 0.3 px of the true lens (median 0.1 px),
and its focal length is within 1 %.
"""

import json

import cv2
import numpy as np
import pytest

from fgam.calibration import (
    Calibration,
    CalibrationError,
    CameraModel,
    PairResidual,
    calibrate_camera,
    fit_calibration,
    read_pairs,
)
from fgam.cli import main

K_TRUE = np.array([[800.0, 0.0, 322.0], [0.0, 805.0, 238.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.28, 0.11, 0.0008, -0.0006, 0.0])
SIZE = (480, 640)  # (height, width)
BOARD = (9, 6)
SQUARE = 10.0
# A work plane 400 mm in front of the camera, tilted a little.
PLANE_RVEC = np.array([0.12, -0.08, 0.03])
PLANE_TVEC = np.array([-150.0, -110.0, 400.0])


def plane_homography():
    """Robot-plane mm -> undistorted pixels of the true camera, and its inverse."""
    r, _ = cv2.Rodrigues(PLANE_RVEC)
    h = K_TRUE @ np.column_stack([r[:, 0], r[:, 1], PLANE_TVEC])
    h = h / h[2, 2]
    return h, np.linalg.inv(h)


def project(mm, dist=DIST_TRUE):
    obj = np.column_stack([mm, np.zeros(len(mm))]).astype(np.float64)
    px, _ = cv2.projectPoints(obj, PLANE_RVEC, PLANE_TVEC, K_TRUE, dist)
    return px.reshape(-1, 2)


def apply(h, pts):
    return cv2.perspectiveTransform(np.asarray(pts, np.float64).reshape(-1, 1, 2), h).reshape(-1, 2)


def true_camera():
    return CameraModel(K_TRUE, DIST_TRUE, SIZE)


def test_homography_recovered_and_outlier_flagged():
    rng = np.random.default_rng(7)
    _, px_to_mm = plane_homography()
    pixels = rng.uniform([40, 40], [600, 440], size=(12, 2))
    robot = apply(px_to_mm, pixels) + rng.normal(0, 0.02, size=(12, 2))
    robot[5] += [10.0, -6.0]  # a mistyped pair
    calib = fit_calibration(pixels, robot, ransac_mm=0.5)
    assert [r.inlier for r in calib.residuals] == [i != 5 for i in range(12)]
    assert calib.residuals[5].error_mm > 5
    assert calib.rms_mm < 0.05
    test = rng.uniform([0, 0], [640, 480], size=(50, 2))
    err = np.hypot(*(calib.to_robot(test) - apply(px_to_mm, test)).T)
    assert err.max() < 0.1 and np.median(err) < 0.03


def test_exactly_four_pairs_fit_exactly():
    _, px_to_mm = plane_homography()
    pixels = np.array([[50.0, 60.0], [590.0, 40.0], [610.0, 430.0], [30.0, 450.0]])
    calib = fit_calibration(pixels, apply(px_to_mm, pixels))
    assert all(r.inlier for r in calib.residuals)
    assert calib.rms_mm < 1e-4
    np.testing.assert_allclose(calib.to_robot([320, 240]), apply(px_to_mm, [[320, 240]]), atol=1e-4)


def test_undistortion_before_the_homography(tmp_path):
    rng = np.random.default_rng(3)
    robot = rng.uniform([0, 0], [300, 220], size=(20, 2))
    pixels = project(robot)  # as the distorting lens sees the marks
    plain = fit_calibration(pixels, robot, ransac_mm=50.0)
    with_lens = fit_calibration(pixels, robot, camera=true_camera())
    assert with_lens.rms_mm < 1e-3
    assert plain.rms_mm > 0.3  # a homography alone cannot absorb the barrel distortion
    test_mm = rng.uniform([0, 0], [300, 220], size=(30, 2))
    test_px = project(test_mm)
    assert np.abs(with_lens.to_robot(test_px) - test_mm).max() < 0.01
    # Saved and loaded, it gives the same numbers (the server's and a library user's).
    path = with_lens.save(tmp_path / "calib.json")
    again = Calibration.load(path)
    np.testing.assert_allclose(again.to_robot(test_px), with_lens.to_robot(test_px), atol=1e-9)
    assert again.camera is not None and again.residuals == with_lens.residuals


@pytest.fixture(scope="module")
def board_images(tmp_path_factory):
    """Chessboard views rendered through the true lens, plus one image without a board."""
    folder = tmp_path_factory.mktemp("boards")
    ss = 2  # supersampling
    h, w = SIZE
    u, v = np.meshgrid((np.arange(w * ss) + 0.5) / ss - 0.5, (np.arange(h * ss) + 0.5) / ss - 0.5)
    pix = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)
    norm = cv2.undistortPoints(pix, K_TRUE, DIST_TRUE, criteria=crit).reshape(-1, 2)
    ray = np.column_stack([norm, np.ones(len(norm))])
    # Views that put the board in each corner of the image and across its middle.
    poses = [
        ((0.2, 0.15, 0.05), (-57, -39.5, 150)),
        ((-0.2, 0.15, -0.05), (-30, -34, 150)),
        ((0.2, -0.15, 0.1), (-57, -10.5, 150)),
        ((-0.2, -0.15, -0.1), (-22.75, -10.5, 150)),
        ((0.3, 0.0, 0.0), (-40, -25, 170)),
        ((0.0, 0.3, 0.3), (-40, -36, 175)),
        ((-0.25, 0.2, -0.3), (-40, -20, 185)),
        ((0.1, -0.3, 0.15), (-40, -25, 175)),
    ]
    for i, (rvec, tvec) in enumerate(poses):
        r, _ = cv2.Rodrigues(np.array(rvec, np.float64))
        to_board = np.linalg.inv(np.column_stack([r[:, 0], r[:, 1], tvec]))
        b = ray @ to_board.T
        x, y = b[:, 0] / b[:, 2], b[:, 1] / b[:, 2]
        cols, rows = BOARD
        inside = (x > -SQUARE) & (x < cols * SQUARE) & (y > -SQUARE) & (y < rows * SQUARE)
        dark = ((np.floor(x / SQUARE) + np.floor(y / SQUARE)) % 2 == 0) & inside
        img = np.where(dark, 25.0, 225.0).reshape(h * ss, w * ss)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / f"view_{i}.png"), np.clip(img, 0, 255).astype(np.uint8))
    cv2.imwrite(str(folder / "no_board.png"), np.full(SIZE, 128, np.uint8))
    return folder


def test_lens_model_recovered(board_images, tmp_path):
    model = calibrate_camera(board_images, "9x6", SQUARE)
    assert model.images_without_board == ("no_board.png",)
    assert len(model.images_used) == 8
    assert model.rms_px < 0.2
    k = model.camera_matrix
    assert abs(k[0, 0] / K_TRUE[0, 0] - 1) < 0.01 and abs(k[1, 1] / K_TRUE[1, 1] - 1) < 0.01
    # Over the part of the image the boards covered (their corners reach 24-627 x 23-452 px).
    grid = np.stack(np.meshgrid(np.linspace(40, 600, 9), np.linspace(40, 440, 7)), -1)
    grid = grid.reshape(-1, 2)
    err = np.hypot(*(model.undistort(grid) - true_camera().undistort(grid)).T)
    assert err.max() < 0.3 and np.median(err) < 0.1
    # The CLI writes the same model and reports the image without a board.
    out = tmp_path / "camera.json"
    code = main(
        [
            "calibrate-camera",
            "--images",
            str(board_images),
            "--board",
            "9x6",
            "--square-mm",
            "10",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    loaded = CameraModel.load(out)
    np.testing.assert_allclose(loaded.camera_matrix, model.camera_matrix)
    assert loaded.images_without_board == ("no_board.png",)


def test_calibrate_cli_prints_errors_and_flags_rejected(tmp_path, capsys):
    rng = np.random.default_rng(11)
    _, px_to_mm = plane_homography()
    pixels = rng.uniform([40, 40], [600, 440], size=(8, 2))
    robot = apply(px_to_mm, pixels)
    robot[2] += [8.0, 8.0]
    lines = ["x,y,X,Y"] + [
        f"{a:.4f},{b:.4f},{c:.4f},{d:.4f}" for (a, b), (c, d) in zip(pixels, robot, strict=True)
    ]
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("\n".join(lines) + "\n")
    out = tmp_path / "calib.json"
    assert main(["calibrate", "--pairs", str(pairs), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("REJECTED by RANSAC") == 1
    assert "RMS error of 7 of 8 pairs" in text
    assert not Calibration.load(out).residuals[2].inlier
    px, mm = read_pairs(pairs)
    np.testing.assert_allclose(px, np.round(pixels, 4))


GOOD = ["0,0,0,0", "100,0,10,0", "100,100,10,10", "0,100,0,10", "50,20,5,2"]
# A rectangle of marks whose last two robot points are swapped: any 4 pairs fit exactly,
# but this fit's horizon (where its denominator w is 0) runs between the marks.
SWAPPED = ["100,100,10,10", "1100,100,110,10", "1100,900,10,90", "100,900,110,90"]


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (GOOD[:3], "3 pair(s) given; a homography needs at least 4"),
        (["0,0,0,0", "10,10,1,1", "20,20,2,2", "30,30,3,3", "40,40,4,4"], "collinear"),
        (["0,0,0,0", "100,0,10,0", "50,0,5,0", "0,100,0,10"], "three of the 4 pixel points"),
        (
            ["0,0,0,0", "100,0,10,0", "200,0,20,0", "300,0,30,0", "0,100,0,10"],
            "4 of the 5 pixel points are collinear: a homography needs 4 points, no three",
        ),
        (
            ["0,0,0,0", "100,3,10,0", "200,0,20,0", "300,1,30,0", "0,100,0,10"],
            "4 of the 5 robot points are collinear",
        ),
        (SWAPPED, "the pairs are crossed (a robot point swapped with another?)"),
        ([*GOOD[:4], "100,100,20,20"], "duplicated pixel point (100, 100)"),
        ([*GOOD[:4], "60,60,10,10"], "duplicated robot point (10, 10)"),
        ([*GOOD[:4], "abc,1,2,3"], "line 5: 'abc' is not a finite number"),
        ([*GOOD[:4], "1,2,3"], "line 5: expected 4 fields"),
        ([*GOOD[:4], "1,2,nan,3"], "line 5: 'nan' is not a finite number"),
        (["x,y,X,Y"], "pairs.csv holds no x, y, X, Y pairs (only a header line)"),
        (
            ["# nothing yet", ""],
            "pairs.csv holds no x, y, X, Y pairs (only blank or comment lines)",
        ),
    ],
    ids=[
        "too-few",
        "collinear",
        "three-collinear",
        "four-of-five-collinear",
        "four-of-five-robot-collinear",
        "swapped",
        "dup-pixel",
        "dup-robot",
        "text",
        "short",
        "nan",
        "header-only",
        "empty",
    ],
)
def test_bad_pairs_one_line_and_no_file(tmp_path, capsys, rows, message):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("\n".join(rows) + "\n")
    out = tmp_path / "calib.json"
    assert main(["calibrate", "--pairs", str(pairs), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [pairs]


def test_bad_files_raise_calibration_error(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        Calibration.load(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "fgam-calibration", "homography": [[1, 0], [0, 1]]}')
    with pytest.raises(CalibrationError, match="malformed homography"):
        Calibration.load(bad)
    with pytest.raises(CalibrationError, match="no BMP, PNG, TIFF or JPEG images"):
        calibrate_camera(tmp_path, "9x6", 10.0)
    with pytest.raises(CalibrationError, match="COLSxROWS"):
        calibrate_camera(tmp_path, "9by6", 10.0)
    with pytest.raises(CalibrationError, match="is not a folder"):
        calibrate_camera(bad, "9x6", 10.0)


def test_random_pairs_are_refused_not_fitted_exactly(tmp_path, capsys):
    # Any 4 pairs fit a homography exactly: RANSAC keeps 4 of 8 random pairs at 0 mm,
    # which must not pass for a calibration.
    rng = np.random.default_rng(5)
    pixels = rng.uniform(0, 1000, size=(8, 2))
    robot = rng.uniform(0, 300, size=(8, 2))
    with pytest.raises(CalibrationError, match=r"only \d of 8 pairs agree within 1.0 mm"):
        fit_calibration(pixels, robot)
    pairs = tmp_path / "pairs.csv"
    pairs.write_text(
        "".join(f"{a},{b},{c},{d}\n" for (a, b), (c, d) in zip(pixels, robot, strict=True))
    )
    out = tmp_path / "calib.json"
    assert main(["calibrate", "--pairs", str(pairs), "--out", str(out)]) == 2
    assert "at least 5, and more than half" in capsys.readouterr().err
    assert not out.exists()


def test_a_fit_kept_by_half_the_pairs_or_fewer_is_refused():
    rng = np.random.default_rng(9)
    _, px_to_mm = plane_homography()
    pixels = rng.uniform([40, 40], [600, 440], size=(10, 2))
    robot = apply(px_to_mm, pixels)
    robot[5:] = rng.uniform(0, 300, size=(5, 2))  # half the pairs mistyped
    with pytest.raises(CalibrationError, match="only 5 of 10 pairs agree"):
        fit_calibration(pixels, robot)
    robot[5] = apply(px_to_mm, pixels[5:6])[0]  # 6 of 10 agree
    calib = fit_calibration(pixels, robot)
    assert sum(r.inlier for r in calib.residuals) == 6 and calib.rms_mm < 1e-3


def test_a_first_line_with_numbers_is_a_pair_not_a_header(tmp_path):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("\n".join(["100,100,0,0x", *GOOD]) + "\n")
    with pytest.raises(CalibrationError, match="line 1: '0x' is not a finite number"):
        read_pairs(pairs)
    pairs.write_text("\n".join(["x_px, y_px, X_mm, Y_mm", *GOOD]) + "\n")
    assert read_pairs(pairs)[0].shape == (5, 2)


def test_malformed_files_are_calibration_errors(tmp_path):
    big = tmp_path / "big.csv"
    big.write_text("\n".join([*GOOD, "1," + "9" * 200_000 + ",2,3"]) + "\n")
    with pytest.raises(CalibrationError, match="line 6: not CSV"):
        read_pairs(big)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CalibrationError, match="nested too deeply"):
        Calibration.load(deep)
    with pytest.raises(CalibrationError, match="nested too deeply"):
        CameraModel.load(deep)
    camera = true_camera().to_dict()
    for key, value in (("images_used", 5), ("image_size", [0, -5])):
        path = tmp_path / f"{key}.json"
        path.write_text(json.dumps({**camera, key: value}))
        with pytest.raises(CalibrationError, match="camera file"):
            CameraModel.load(path)
    with pytest.raises(CalibrationError, match="at most 100 a side"):
        calibrate_camera(tmp_path, "100000x100000", 10.0)


def test_files_of_another_version_or_an_impossible_camera_are_refused(tmp_path):
    camera = true_camera().to_dict()
    saved = Calibration(np.eye(3), None, (), 0.0).to_dict()
    assert camera["version"] == saved["version"] == 1
    for version in (2, "1", None, 1.0):
        for name, d, load in (("cam", camera, CameraModel.load), ("cal", saved, Calibration.load)):
            path = tmp_path / f"{name}.json"
            path.write_text(json.dumps({**d, "version": version}))
            with pytest.raises(CalibrationError, match=f"of version {version!r}; this fgam reads"):
                load(path)
    unversioned = tmp_path / "unversioned.json"
    unversioned.write_text(json.dumps({k: v for k, v in saved.items() if k != "version"}))
    assert Calibration.load(unversioned).rms_mm == 0.0  # written by hand, read as version 1
    singular = np.array(camera["camera_matrix"])
    for row, col, value in ((0, 0, 0.0), (1, 1, -800.0), (2, 2, 0.0), (2, 0, 1e-3)):
        bad = singular.copy()
        bad[row, col] = value
        path = tmp_path / "k.json"
        path.write_text(json.dumps({**camera, "camera_matrix": bad.tolist()}))
        with pytest.raises(CalibrationError, match="is not one of a camera"):
            CameraModel.load(path)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "70000"], "argument --port: must be a port from 1 to 65535, got 70000"),
        (["--tcp-port", "0"], "argument --tcp-port: must be a port from 1 to 65535, got 0"),
        (["--keep-max-mb", "inf"], "argument --keep-max-mb: must be a positive number, got 'inf'"),
        (["--max-body-mb", "nan"], "argument --max-body-mb: must be a positive number, got 'nan'"),
        (["--port", "abc"], "argument --port: must be an integer, got 'abc'"),
        (["--workers", "1.5"], "argument --workers: must be an integer >= 1, got '1.5'"),
    ],
)
def test_serve_refuses_ports_and_sizes_out_of_range(capsys, args, message):
    with pytest.raises(SystemExit) as exc:
        main(["serve", *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_an_output_that_cannot_be_written_is_refused_before_the_fit(tmp_path, capsys):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("\n".join(GOOD) + "\n")
    folder = tmp_path / "calib.json"
    folder.mkdir()
    assert main(["calibrate", "--pairs", str(pairs), "--out", str(folder)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "exists and is not a file" in captured.err


def _rows(rows):
    arr = np.array([[float(v) for v in r.split(",")] for r in rows])
    return arr[:, :2], arr[:, 2:]


def test_swapped_robot_points_are_refused_and_never_map_to_the_origin():
    pixels, robot = _rows(SWAPPED)
    with pytest.raises(CalibrationError, match=r"the pairs are crossed \(a robot point swapped"):
        fit_calibration(pixels, robot)
    # What an older fgam wrote for them: its w is +0.8 at two pairs and -0.8 at the others,
    # and OpenCV mapped the points near w = 0 to (0, 0).
    h, _ = cv2.findHomography(pixels, robot, 0)
    old = Calibration(
        h / h[2, 2],
        residuals=tuple(
            PairResidual(tuple(a), tuple(b), 0.0, True) for a, b in zip(pixels, robot, strict=True)
        ),
        rms_mm=0.0,
    )
    mapped = old.to_robot([[600, 500], [600, 500.00001], [600, 499.9]])
    assert np.isnan(mapped).all()


def test_a_hand_edited_file_with_swapped_pairs_is_refused(tmp_path):
    pixels, robot = _rows(SWAPPED)
    robot[[2, 3]] = robot[[3, 2]]  # the pairs in their right order
    path = fit_calibration(pixels, robot).save(tmp_path / "calib.json")
    assert Calibration.load(path).rms_mm < 1e-6
    d = json.loads(path.read_text())
    d["pairs"][2]["robot_mm"], d["pairs"][3]["robot_mm"] = (
        d["pairs"][3]["robot_mm"],
        d["pairs"][2]["robot_mm"],
    )
    robot[[2, 3]] = robot[[3, 2]]
    h, _ = cv2.findHomography(pixels, robot, 0)
    d["homography"] = (h / h[2, 2]).tolist()
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"calib.json.*: the pairs are crossed"):
        Calibration.load(path)


def test_to_robot_gives_nan_on_and_beyond_the_horizon():
    _, px_to_mm = plane_homography()
    pixels = np.array([[50.0, 60.0], [590.0, 40.0], [610.0, 430.0], [30.0, 450.0], [300, 250]])
    calib = fit_calibration(pixels, apply(px_to_mm, pixels))
    # The image's horizon: the line the homography sends to infinity, far off the image.
    a, b, c = calib.homography[2]
    normal = np.array([a, b]) / np.hypot(a, b)
    on = -c * normal / np.hypot(a, b)  # the point of the horizon nearest the image origin
    assert abs(a * on[0] + b * on[1] + c) < 1e-9 and np.hypot(*on) > 5000
    toward = -np.sign(c) * normal  # from the marks across the horizon
    points = [on, on + toward * 1e-6, on + toward * 100, on + toward * 1e5, on - toward * 100]
    mapped = calib.to_robot(points)
    assert np.isnan(mapped[:4]).all()  # on it, just and far beyond it: no robot point
    assert np.isfinite(mapped[4]).all() and np.abs(mapped[4]).max() > 1e3  # before it
    inside = calib.to_robot([[320, 240], on + toward * 100])
    np.testing.assert_allclose(inside[0], apply(px_to_mm, [[320, 240]])[0], atol=1e-6)
    assert np.isnan(inside[1]).all()


def test_four_collinear_of_six_pairs_with_four_in_general_position_fit():
    _, px_to_mm = plane_homography()
    line = [[100.0, 240.0], [230.0, 240.0], [370.0, 240.0], [500.0, 240.0]]
    pixels = np.array([*line, [150.0, 80.0], [450.0, 420.0]])
    calib = fit_calibration(pixels, apply(px_to_mm, pixels))
    assert all(r.inlier for r in calib.residuals) and calib.rms_mm < 1e-4
    test = np.random.default_rng(2).uniform([0, 0], [640, 480], size=(30, 2))
    assert np.abs(calib.to_robot(test) - apply(px_to_mm, test)).max() < 1e-3


def test_ransac_inliers_on_one_line_but_one_are_refused():
    # 4 of 6 pairs on one line pass before the fit; the one pair off it that agrees with
    # them (5 inliers) leaves the fit undetermined once RANSAC rejects the sixth.
    pixels = np.array([[0, 0], [100, 0], [200, 0], [300, 0], [0, 100], [300, 100]], float)
    robot = pixels * 0.1
    robot[5] += [7.0, -5.0]
    with pytest.raises(
        CalibrationError,
        match=r"4 of the 5 pairs that agree within 1.0 mm are collinear \(pixel points\)",
    ):
        fit_calibration(pixels, robot)


def test_a_file_whose_pairs_lie_on_one_line_but_one_is_refused(tmp_path):
    pixels = np.array([[0, 0], [100, 0], [200, 0], [300, 0], [0, 100.0]])
    path = fit_calibration(
        np.array([[0, 0], [300, 0], [300, 100], [0, 100], [150, 50.0]]),
        np.array([[0, 0], [30, 0], [30, 10], [0, 10], [15, 5.0]]),
    ).save(tmp_path / "calib.json")
    assert Calibration.load(path).rms_mm < 1e-6
    d = json.loads(path.read_text())  # an old file, fitted before the rule
    for pair, px in zip(d["pairs"], pixels.tolist(), strict=True):
        pair["pixel"], pair["robot_mm"] = px, [v / 10 for v in px]
    path.write_text(json.dumps(d))
    with pytest.raises(
        CalibrationError, match="4 of the 5 pixel points of its pairs are collinear"
    ):
        Calibration.load(path)


def test_a_file_of_a_homography_alone_maps_as_its_negative_does():
    h = np.array([[0.1, 0.01, 5.0], [-0.02, 0.1, 3.0], [1e-5, 2e-5, 1.0]])
    px = np.array([[100.0, 200.0], [1200.0, 1000.0]])
    for scale in (1.0, -3.0):  # the same mapping: a homography is up to scale
        np.testing.assert_allclose(Calibration(h * scale).to_robot(px), apply(h, px), rtol=1e-9)


def _square_calibration():
    pixels = np.array([[100, 100], [1100, 120], [1150, 900], [90, 950]], float)
    return fit_calibration(pixels, pixels * 0.1)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("pixel", [1, 2, 3], r"pair 1: pixel must be 2 finite numbers, got \[1, 2, 3\]"),
        ("pixel", [float("nan"), 2], r"pair 1: pixel must be 2 finite numbers, got \[NaN, 2\]"),
        ("pixel", [1], r"pair 1: pixel must be 2 finite numbers, got \[1\]"),
        ("robot_mm", [True, 2], r"pair 1: robot_mm must be 2 finite numbers, got \[true, 2\]"),
        ("robot_mm", ["1", 2], r"pair 1: robot_mm must be 2 finite numbers, got \[\"1\", 2\]"),
        ("robot_mm", 5, r"pair 1: robot_mm must be 2 finite numbers, got 5"),
        ("error_mm", "0", r"pair 1: error_mm must be a number, got \"0\""),
        ("inlier", "false", r"pair 1: inlier must be true or false, got \"false\""),
    ],
)
def test_a_malformed_pair_in_a_file_is_named(tmp_path, key, value, message):
    d = _square_calibration().to_dict()
    d["pairs"][0][key] = value
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"calib.json': " + message):
        Calibration.load(path)


def test_pairs_that_are_not_a_list_of_objects_are_refused(tmp_path):
    d = _square_calibration().to_dict()
    path = tmp_path / "calib.json"
    for pairs, message in (
        ({"0": d["pairs"][0]}, "pairs must be a list"),
        ([[1, 2, 3, 4]], r"pair 1 must be an object, got \[1, 2, 3, 4\]"),
        ([{"pixel": [1, 2]}], "pair 1 has no 'robot_mm'"),
    ):
        path.write_text(json.dumps({**d, "pairs": pairs}))
        with pytest.raises(CalibrationError, match=message):
            Calibration.load(path)
    path.write_text(json.dumps({**d, "pairs": d["pairs"][::-1]}))
    assert Calibration.load(path).residuals[0].pixel == tuple(d["pairs"][-1]["pixel"])


# [] is the README's [(p.x, p.y) for p in result.points] for an alarm without points.
@pytest.mark.parametrize("empty", [[], (), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2), int)])
def test_no_points_map_to_an_empty_array(empty):
    mm = _square_calibration().to_robot(empty)
    assert mm.shape == (0, 2) and mm.dtype == np.float64


@pytest.mark.parametrize(
    ("points", "message"),
    [
        ([("1", "x")], r"got text: \[\('1', 'x'\)\]"),
        ("12", "got text '12'"),
        ([(1, 2), (3,)], "got points of different lengths"),
        ([(1, 2j)], "got complex numbers"),
        ([(True, False)], "got bools"),
        (np.array([[True, False]]), "got bools"),
        ([(1, None)], r"got None \(a NoneType\)"),
        ({"x": 1, "y": 2}, r"got \{'x': 1, 'y': 2\} \(a dict\)"),
        ([(10**400, 1)], "finite numbers, got one too large for a float"),
        ([[]], r"an \(n, 2\) array of \(x, y\), got shape \(1, 0\)"),
        ([(1.0, float("nan"))], r"finite numbers, got \[1.0, nan\] at index 0"),
        ([(1, 2), (3, float("inf"))], r"finite numbers, got \[3.0, inf\] at index 1"),
    ],
)
def test_to_robot_refuses_what_is_not_points_of_numbers(points, message):
    with pytest.raises(CalibrationError, match=r"^points must be .*" + message):
        _square_calibration().to_robot(points)


def test_to_robot_refuses_point_objects_and_says_what_to_pass():
    from fgam import Point

    point = Point(612.4, 388.1, 0.9, (600, 380, 620, 396), 0.95, 0)
    calib = _square_calibration()
    for points in ([point], point):
        with pytest.raises(CalibrationError, match=r"got a Point: pass its \(x, y\)"):
            calib.to_robot(points)
    np.testing.assert_allclose(calib.to_robot([(point.x, point.y)]), [[61.24, 38.81]], atol=1e-9)


def test_to_robot_takes_ints_floats_and_numpy_scalars_alike():
    calib = _square_calibration()
    want = calib.to_robot(np.array([[100.0, 200.0], [300.0, 400.0]]))
    for points in (
        [[100, 200], [300, 400]],
        [(np.float32(100), np.int64(200)), (300.0, 400)],
        np.array([[100, 200], [300, 400]], np.int32),
        np.array([[100, 200], [300, 400]], object),
    ):
        np.testing.assert_allclose(calib.to_robot(points), want, rtol=1e-12)
    np.testing.assert_allclose(calib.to_robot((100, 200)), want[:1], rtol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"camera": "cam.json"},
            r"camera must be a CameraModel or None, got str 'cam.json' \(load a file with "
            r"CameraModel.load\)",
        ),
        ({"camera": {"camera_matrix": []}}, "camera must be a CameraModel or None, got dict"),
        ({"ransac_mm": "1"}, "ransac_mm, the RANSAC threshold, must be a number > 0 mm, got '1'"),
        ({"ransac_mm": True}, "ransac_mm, the RANSAC threshold, must be a number > 0 mm"),
        ({"ransac_mm": float("nan")}, "ransac_mm, the RANSAC threshold, must be a number > 0"),
        ({"ransac_mm": 0}, "ransac_mm, the RANSAC threshold, must be a number > 0 mm, got 0"),
    ],
)
def test_fit_calibration_names_a_bad_argument(kwargs, message):
    pixels = np.array([[100, 100], [1100, 120], [1150, 900], [90, 950], [600, 500]], float)
    with pytest.raises(CalibrationError, match=message):
        fit_calibration(pixels, pixels * 0.1, **kwargs)


def test_calibrate_camera_names_a_square_size_that_is_not_a_number(tmp_path):
    for square in ("10", None, -1.0):
        with pytest.raises(CalibrationError, match="square_mm, the square size, must be a number"):
            calibrate_camera(tmp_path, "9x6", square)
