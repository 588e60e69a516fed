"""The results log, the kept-image store under its cap, statistics and the review loop."""

import hashlib
import json
import os
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest
from _serve import alarm_image, encode, scene_images

from fgam.attention import cpu_cores, physical_cores
from fgam.cli import main
from fgam.dataset import load_coco
from fgam.errors import FgamError
from fgam.serve.affinity import CoreSteering
from fgam.serve.log import PRUNE_BATCH, PRUNE_EVERY, Record, ResultsLog, Retention, open_readonly
from fgam.serve.service import CellService, ServeConfig
from fgam.serve.stats import compute_stats, parse_since
from fgam.serve.store import ImageStore


def test_log_round_trip_in_wal_mode(tmp_path):
    log = ResultsLog(tmp_path / "r.sqlite")
    rec = Record(
        time=1.5,
        protocol="http",
        status="ok",
        http_status=200,
        station="a",
        points_px=[[1.0, 2.0]],
        timings={"localize": {"total": 3.0}},
        latency_ms=4.0,
    )
    first = log.insert(rec)
    second = log.insert(Record(time=2.0, protocol="tcp", status="refused", http_status=400))
    assert second == first + 1 and rec.id == first
    row = log.get(first)
    assert row["points_px"] == [[1.0, 2.0]] and row["timings"]["localize"]["total"] == 3.0
    assert [r["id"] for r in log.query(status="refused")] == [second]
    assert [r["id"] for r in log.query(since=1.9)] == [second]
    log.close()
    with sqlite3.connect(tmp_path / "r.sqlite") as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    with pytest.raises(sqlite3.IntegrityError):
        ResultsLog(tmp_path / "r.sqlite").insert(
            Record(time=0.0, protocol="http", status="maybe", http_status=200)
        )


def _ids(path):
    with sqlite3.connect(path) as conn:
        return [r[0] for r in conn.execute("SELECT id FROM results ORDER BY id")]


def _row(t, status="ok"):
    return Record(time=t, protocol="http", status=status, http_status=200)


def test_retention_by_rows_deletes_the_oldest(tmp_path):
    db = tmp_path / "r.sqlite"
    log = ResultsLog(db)
    for i in range(30):
        log.insert(_row(1000.0 + i))
    log.close()
    # Opened with a limit, the log is pruned at once, oldest first; ids are not reused.
    log = ResultsLog(db, retention=Retention(rows=10))
    assert _ids(db) == list(range(21, 31))
    assert log.retention.every == 1  # an eighth of 10, at least 1
    new = log.insert(_row(2000.0))
    assert new == 31
    deadline = time.monotonic() + 10
    while len(_ids(db)) > 10 and time.monotonic() < deadline:
        time.sleep(0.02)  # the pruning thread, woken by the insert
    assert _ids(db) == list(range(22, 32))
    log.close()
    # Batches: more rows to delete than one transaction takes.
    log = ResultsLog(db)
    for i in range(PRUNE_BATCH + 50):
        log.insert(_row(3000.0 + i))
    log.retention = Retention(rows=5)
    assert log.prune() == PRUNE_BATCH + 50 + 10 - 5
    assert len(_ids(db)) == 5 and _ids(db)[-1] == 31 + PRUNE_BATCH + 50
    log.close()


def test_retention_by_age_and_both(tmp_path):
    db = tmp_path / "r.sqlite"
    log = ResultsLog(db)
    day = 86400.0
    for t in (0.0, 1 * day, 2 * day, 3 * day, 3.5 * day, 4 * day):
        log.insert(_row(t, "refused"))  # refusals are rows like any other
    log.retention = Retention(days=1.5)
    assert log.prune(now=4 * day) == 3  # older than 2.5 days: times 0, 1 and 2 days
    assert _ids(db) == [4, 5, 6]
    log.retention = Retention(rows=2, days=10)
    assert log.prune(now=4 * day) == 1 and _ids(db) == [5, 6]
    log.close()
    assert Retention(rows=800).every == 100 and Retention(rows=10**6).every == PRUNE_EVERY
    for bad in (dict(rows=0), dict(days=0), dict(days=-1.0)):
        with pytest.raises(FgamError):
            Retention(**bad)


def test_serve_retain_rows_caps_the_log(tmp_path):
    pytest.importorskip("fastapi")
    from _serve import Server, post_image

    server = Server(tmp_path, "--retain-rows", "4").start()
    try:
        body = encode(scene_images(1)[0], ".bmp")
        ids = [post_image(server.port, body)[2]["id"] for _ in range(6)]
        ids.append(post_image(server.port, b"not an image")[2]["id"])  # a refusal counts too
        deadline = time.monotonic() + 10
        while len(_ids(server.db)) > 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _ids(server.db) == ids[-4:]
    finally:
        server.stop()


def test_not_a_database_is_one_error(tmp_path):
    bad = tmp_path / "r.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(FgamError, match="results database"):
        ResultsLog(bad)
    with pytest.raises(FgamError, match="does not exist"):
        open_readonly(tmp_path / "absent.sqlite")
    with pytest.raises(FgamError, match="is a folder, not a file"):
        open_readonly(tmp_path)


def test_store_deletes_oldest_first_under_the_cap(tmp_path):
    store = ImageStore(tmp_path / "kept", cap_bytes=3000)
    names = []
    for i in range(5):
        sha = f"{i:064x}"
        names.append(store.put(sha, "png", bytes([i]) * 1000))
        time.sleep(0.01)
    assert store.total_bytes == 3000
    assert [store.path(n) is not None for n in names] == [False, False, True, True, True]
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == sorted(names[2:])
    assert store.put("f" * 64, "png", bytes(4000)) is None  # larger than the cap: not kept
    assert store.put(f"{4:064x}", "png", bytes([4]) * 1000) == names[4]  # already kept
    # A new store on the same folder counts what is there.
    again = ImageStore(tmp_path / "kept", cap_bytes=2000)
    assert again.total_bytes == 2000
    assert again.path(names[2]) is None and again.path(names[4]) is not None
    assert again.path("../../etc/passwd") is None
    with pytest.raises(ValueError, match="not a kept-image name"):
        store.put("../x", "png", b"1")


def test_stats_figures(tmp_path):
    log = ResultsLog(tmp_path / "r.sqlite")
    rows = (
        [("ok", None, float(i)) for i in range(1, 8)]
        + [("alarm", "few_rois", 50.0), ("alarm", "few_rois,rival", 60.0)]
        + [("refused", "image", None), ("refused", "overload", None)]
    )
    for i, (status, reason, lat) in enumerate(rows):
        code = 400 if status == "refused" else 200
        log.insert(Record(1000.0 + i, "http", status, code, "a", reason=reason, latency_ms=lat))
    s = compute_stats(log.reader(), window=1000)
    assert (s["requests"], s["ok"], s["alarm"], s["refused"]) == (11, 7, 2, 2)
    assert s["ok_rate"] == pytest.approx(7 / 9)
    assert s["alarms_by_reason"] == {"few_rois": 2, "rival": 1}
    assert s["refused_by_reason"] == {"image": 1, "overload": 1}
    lat = [1, 2, 3, 4, 5, 6, 7, 50, 60]
    assert s["latency_ms"]["p50"] == pytest.approx(np.percentile(lat, 50))
    assert s["latency_ms"]["p99"] == pytest.approx(np.percentile(lat, 99))
    assert s["stations"] == {"a": 9}
    recent = compute_stats(log.reader(), since=1007.0, window=1)
    assert (recent["requests"], recent["alarm"], recent["latency_ms"]["n"]) == (4, 2, 1)
    assert recent["latency_ms"]["p50"] == 60.0


def test_parse_since():
    assert parse_since("2h", now=10000.0) == 10000.0 - 7200
    assert parse_since("1700000000") == 1700000000.0
    assert parse_since("2024-01-01T00:00:00") == 1704067200.0
    with pytest.raises(FgamError, match="give a duration"):
        parse_since("last tuesday")
    # ISO 8601's basic date, not 1970; numbers that cannot be unix seconds refused
    assert parse_since("20991231") == parse_since("2099-12-31") == 4102358400.0
    for text, why in (
        ("2099", "has 10 digits"),
        ("3600", "has 10 digits"),
        ("1700000000000", "not milliseconds"),
        ("nan", "give a duration"),
    ):
        with pytest.raises(FgamError, match=why):
            parse_since(text)
    with pytest.raises(FgamError, match="^since 'x': give a duration"):
        parse_since("x", name="since")


@pytest.mark.parametrize("threads", [1, physical_cores()])
def test_the_sha256_beside_localizing_or_in_turn(tmp_path, threads):
    # One request in flight: with 1 onnxruntime thread a machine of 2 cores or more has a
    # core to spare and hashes beside localizing; with a thread per core it hashes in
    # turn. The same digest.
    config = ServeConfig(db=tmp_path / "r.sqlite", workers=2, threads=threads)
    service = CellService(config)
    try:
        assert service._spare_core() == (threads < physical_cores())
        data = encode(scene_images(1)[0], ".jpg")
        answer = service.localize(data, None, None, "http", "t", time.time(), time.perf_counter())
        digest = hashlib.sha256(data).hexdigest()
        assert answer.payload["image"]["sha256"] == digest
        assert service.log.get(answer.id)["sha256"] == digest
        assert answer.payload["timings_ms"]["hash_wait"] >= 0
        if service._spare_core() and CoreSteering().enabled:
            # Beside: the hasher moved itself off the core of the thread that localized.
            (hasher,) = service._hasher._threads  # this service's one hasher thread
            assert os.sched_getaffinity(hasher.native_id) < set(cpu_cores())
    finally:
        service.close()


@pytest.fixture(scope="module")
def reviewed_log(tmp_path_factory):
    """A log written by a real CellService: one alarm twice, one ok image."""
    work = tmp_path_factory.mktemp("review")
    service = CellService(ServeConfig(db=work / "r.sqlite", keep=work / "kept"))
    bodies = [encode(alarm_image(), ".png"), encode(scene_images(1)[0], ".bmp")]
    answers = []
    for data in (bodies[0], bodies[1], bodies[0]):
        t0 = time.perf_counter()
        answers.append(service.localize(data, None, None, "http", "test", time.time(), t0))
    service.close()
    return work, answers


def test_review_writes_alarm_images_and_a_coco_file(reviewed_log, tmp_path, capsys):
    work, answers = reviewed_log
    assert [a.ok for a in answers] == [False, True, False]
    out = tmp_path / "review"
    code = main(
        ["review", "--db", str(work / "r.sqlite"), "--keep", str(work / "kept"), "--out", str(out)]
    )
    assert code == 0
    assert "1 alarm image(s) and 1 candidate(s)" in capsys.readouterr().out
    data = load_coco(out / "review.json")  # the training side's own loader accepts it
    assert len(data.images) == 1 and len(data.images[0].annotations) == 1
    rec = data.images[0]
    assert (data.path(rec)).read_bytes() == (
        work / "kept" / rec.file_name.split("/")[1]
    ).read_bytes()
    first = answers[0].payload
    point = first["points"][0]
    assert data.images[0].annotations[0].point == pytest.approx((point["x"], point["y"]))
    info = json.loads((out / "review.json").read_text())["info"]
    assert info["records"][0]["record_id"] == answers[0].id
    assert info["records"][0]["candidates"][0]["status"] == "accepted"
    assert info["records"][1] == {"image_id": 1, "record_id": answers[2].id, "repeat": True}


def test_the_uncorrected_review_file_is_refused_for_training(reviewed_log, tmp_path, capsys):
    # Its labels are the model's candidates, wrong ones among them, until a person has
    # corrected them (in CVAT or Label Studio, whose export has an info block of its own).
    work, _ = reviewed_log
    out = tmp_path / "review"
    assert (
        main(
            [
                "review",
                "--db",
                str(work / "r.sqlite"),
                "--keep",
                str(work / "kept"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    review = out / "review.json"
    capsys.readouterr()
    for argv in (
        ["train", "--data", str(review), "--out", str(tmp_path / "model")],
        ["evaluate", "--data", str(review)],
        ["merge", str(review), str(review), "--out", str(tmp_path / "all.json")],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "this is fgam review's file of candidates, right and wrong, to correct" in err
        assert "use the COCO keypoints file exported from there" in err
    assert not (tmp_path / "model").exists() and not (tmp_path / "all.json").exists()
    doc = json.loads(review.read_text())
    doc["info"] = {"description": "", "contributor": "", "version": ""}  # as CVAT exports
    corrected = out / "corrected.json"
    corrected.write_text(json.dumps(doc))
    assert main(["merge", str(corrected), "--out", str(tmp_path / "all.json")]) == 0
    assert len(load_coco(tmp_path / "all.json").images) == 1


def test_review_and_stats_errors_are_one_line(tmp_path, capsys):
    code = main(
        ["review", "--db", str(tmp_path / "x.sqlite"), "--keep", str(tmp_path)]
        + [
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not exist" in err[0]
    code = main(["stats", "--db", str(tmp_path / "x.sqlite")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not exist" in err[0]


def test_runtime_and_stats_do_not_import_the_web_stack():
    code = (
        "import sys, fgam, fgam.cli, fgam.calibration, fgam.review, fgam.serve.service\n"
        "fgam.cli.build_parser()\n"
        "bad = {'fastapi', 'uvicorn', 'starlette', 'torch'} & set(sys.modules)\n"
        "assert not bad, bad\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_stats_kept_from_call_to_call_add_only_the_new_rows(tmp_path):
    from fgam.serve.stats import StatsCache

    log = ResultsLog(tmp_path / "r.sqlite")
    log.retention = Retention(rows=40)  # pruned below by hand alone, not by its thread
    cache = StatsCache(log)
    reasons = [("ok", None), ("alarm", "few_rois"), ("refused", "image"), ("alarm", "rival")]
    for i in range(60):
        status, reason = reasons[i % 4]
        code = 400 if status == "refused" else 200
        station = None if i % 3 else "a"
        log.insert(Record(1000.0 + i, "tcp", status, code, station, reason=reason, latency_ms=i))
        if i % 7 == 0:
            log.prune()  # rows deleted: the kept counts start over
        if i % 5 == 0:
            assert compute_stats(log.reader(), cache=cache) == compute_stats(log.reader())
    assert compute_stats(log.reader(), cache=cache) == compute_stats(log.reader())
    assert log.prunes > 0 and cache.upto == _ids(tmp_path / "r.sqlite")[-1] == 60
    # with `since`, the rows are counted afresh
    assert compute_stats(log.reader(), since=1050.0, cache=cache)["requests"] == 10
    log.close()


def test_a_moved_log_and_ids_no_row_can_have(tmp_path):
    log = ResultsLog(tmp_path / "r.sqlite")
    first = log.insert(_row(1.0))
    assert log.get(first) is not None
    for bad in (0, -1, 2**63, 10**20):
        assert log.get(bad) is None
    (tmp_path / "archive").mkdir()
    for p in tmp_path.glob("r.sqlite*"):
        p.rename(tmp_path / "archive" / p.name)
    with pytest.raises(FgamError, match="was moved, deleted or replaced while the server runs"):
        log.get(first)
    # another log at the path is not read as this one's
    other = ResultsLog(tmp_path / "r.sqlite")
    other.insert(_row(2.0, "refused"))
    with pytest.raises(FgamError, match="moved, deleted or replaced"):
        log.query()
    assert log.insert(_row(3.0)) == first + 1  # still written, to the file it opened
    other.close()
    log.close()


def _read_only(folder) -> bool:
    """Make `folder` unwritable: its mode for a user, the immutable attribute for root
    (who may write any folder); False where neither can be had."""
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return True
    return subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0


def test_a_cleanly_closed_log_in_a_read_only_folder_is_read(tmp_path, capsys):
    folder = tmp_path / "share"
    folder.mkdir()
    log = ResultsLog(folder / "r.sqlite")
    log.insert(_row(1.0))
    log.close()
    assert not (folder / "r.sqlite-wal").exists()
    if not _read_only(folder):
        pytest.skip("no way to make a folder read-only here (chattr)")
    try:
        assert not os.access(folder, os.W_OK)
        assert main(["stats", "--db", str(folder / "r.sqlite")]) == 0
        assert "requests: 1" in capsys.readouterr().out
    finally:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        folder.chmod(0o755)


def test_a_copy_without_its_wal_is_named_as_such(tmp_path):
    conn = sqlite3.connect(tmp_path / "x.sqlite")
    conn.execute("CREATE TABLE other (a)")
    conn.commit()
    conn.close()
    with pytest.raises(FgamError, match="a copy of a log in use needs its -wal file beside it"):
        open_readonly(tmp_path / "x.sqlite")


def test_a_kept_image_deleted_behind_the_store_is_written_again(tmp_path):
    store = ImageStore(tmp_path / "kept", cap_bytes=3000)
    name = store.put("a" * 64, "png", b"12345")
    (tmp_path / "kept" / name).unlink()  # the folder cleared after a review
    assert store.put("a" * 64, "png", b"12345") == name
    assert (tmp_path / "kept" / name).read_bytes() == b"12345" and store.total_bytes == 5
    (tmp_path / "file").write_bytes(b"")
    with pytest.raises(FileExistsError, match="is a file"):
        ImageStore(tmp_path / "file", cap_bytes=10)


def test_review_run_again_removes_the_earlier_runs_images(reviewed_log, tmp_path):
    import shutil

    from fgam.review import write_review

    work, _ = reviewed_log
    out = tmp_path / "review"
    first = write_review(work / "r.sqlite", work / "kept", out)
    assert first.images == 1 and first.removed == 0
    # an earlier run that held one more image: review.json lists it, images/ holds it
    doc = json.loads((out / "review.json").read_text())
    gone = "0" * 64 + ".png"
    (out / "images" / gone).write_bytes(b"an image of an earlier review")
    doc["images"].append({**doc["images"][0], "id": 99, "file_name": f"images/{gone}"})
    (out / "review.json").write_text(json.dumps(doc))
    unlisted = out / "images" / ("1" * 64 + ".png")  # not the review's: left alone
    unlisted.write_bytes(b"put there by hand")
    again = write_review(work / "r.sqlite", work / "kept", out)
    assert again.removed == 1 and not (out / "images" / gone).exists() and unlisted.exists()
    # the server's own --keep folder as the review's images/: nothing of it is deleted
    cell = tmp_path / "cell"
    shutil.copytree(work / "kept", cell / "images")
    (cell / "images" / gone).write_bytes(b"another kept image of the server")
    write_review(work / "r.sqlite", cell / "images", cell)
    doc = json.loads((cell / "review.json").read_text())
    doc["images"].append({**doc["images"][0], "id": 99, "file_name": f"images/{gone}"})
    (cell / "review.json").write_text(json.dumps(doc))
    kept = sorted(p.name for p in (cell / "images").iterdir())
    assert write_review(work / "r.sqlite", cell / "images", cell).removed == 0
    assert sorted(p.name for p in (cell / "images").iterdir()) == kept


def _into_a_closed_pipe(*args: str) -> subprocess.CompletedProcess:
    """``fgam ARGS | head -0``: the command, its stdout a pipe nobody reads."""
    read, write = os.pipe()
    os.close(read)
    try:
        return subprocess.run(
            [sys.executable, "-m", "fgam.cli", *args],
            stdout=write,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
        )
    finally:
        os.close(write)


def test_output_to_a_reader_gone_away_is_no_error(tmp_path):
    log = ResultsLog(tmp_path / "r.sqlite")
    log.insert(_row(1.0))
    log.close()
    out = _into_a_closed_pipe("stats", "--db", str(tmp_path / "r.sqlite"))
    # no message; the status of a process that a SIGPIPE ends, as a shell's pipefail expects
    assert out.returncode == 141 and out.stderr == ""
    # an alarm whose output was cut is no success either
    blank = tmp_path / "blank.png"
    blank.write_bytes(encode(np.full((1024, 1280), 90, np.uint8), ".png"))
    out = _into_a_closed_pipe("localize", str(blank))
    assert out.returncode == 141 and out.stderr == ""


def test_start_up_errors_name_the_option(tmp_path):
    afile = tmp_path / "a.png"
    afile.write_bytes(b"")
    cases = [
        ({"keep": afile}, f"--keep {str(afile)!r}: the kept-image folder {str(afile)!r} is a file"),
        ({"image_dir": afile}, f"--image-dir {str(afile)!r} is not a folder"),
        ({"image_dir": tmp_path / "none"}, "--image-dir"),
        ({"calibrations": {"a": tmp_path / "nope.json"}}, "--calibration a: "),
        ({"db": tmp_path}, f"--db {str(tmp_path)!r} is a folder, not a database file"),
    ]
    for fields, message in cases:
        config = ServeConfig(**{"db": tmp_path / "r.sqlite", **fields})
        with pytest.raises(FgamError) as err:
            CellService(config)
        assert str(err.value).startswith(message), (fields, str(err.value))


def test_points_past_the_calibrations_horizon_are_an_alarm_not_millimetres(tmp_path):
    from fgam.calibration import Calibration, fit_calibration

    # A steep view whose horizon (w = 0) runs down the image at x = 500, the pairs left of it
    h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1 / 500, 0.0, 1.0]])
    pixels = np.array([[0, 0], [300, 0], [300, 1024], [0, 1024], [150, 512.0]])
    w = pixels @ h[2, :2] + h[2, 2]
    robot = (pixels @ h[:2, :2].T + h[:2, 2]) / w[:, None]
    path = fit_calibration(pixels, robot).save(tmp_path / "steep.json")
    calib = Calibration.load(path)
    service = CellService(ServeConfig(db=tmp_path / "r.sqlite", keep=tmp_path / "kept"))
    try:
        gray = scene_images(1)[0]
        plain = service.localize(encode(gray, ".png"), None, None, "http", "t", time.time(), 0.0)
        assert plain.payload["ok"] and all(p["x"] > 500 for p in plain.payload["points"])
        t0 = time.perf_counter()
        answer = service.localize(encode(gray, ".png"), "s", calib, "http", "t", time.time(), t0)
    finally:
        service.close()
    body = answer.payload
    assert not body["ok"] and "horizon of the station's calibration" in body["alarm"]
    assert body["points_mm"] == [[None, None], [None, None]]
    row = service.log.get(answer.id)
    assert row["status"] == "alarm" and row["reason"].split(",")[0] == "calibration"
    assert row["kept"] is not None  # kept, as every alarm's image is


def test_an_image_of_another_size_than_the_stations_lens_model_is_refused(tmp_path):
    from fgam.calibration import CameraModel, fit_calibration
    from fgam.serve.service import Refused

    camera = CameraModel(
        np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]), np.zeros(5), (480, 640)
    )
    pixels = np.array([[0, 0], [600, 0], [600, 400], [0, 400], [300, 200.0]])
    calib = fit_calibration(pixels, pixels * 0.1, camera=camera)
    service = CellService(ServeConfig(db=tmp_path / "r.sqlite"))
    try:
        data = encode(scene_images(1)[0], ".png")
        with pytest.raises(Refused) as err:
            service.localize(data, "s", calib, "http", "t", time.time(), time.perf_counter())
        assert err.value.status == 400 and err.value.code == "image"
        assert "the image is 1024x1280 px, the lens model of station 's' was calibrated on " in (
            err.value.message
        )
        assert service.log.get(err.value.record_id)["status"] == "refused"
    finally:
        service.close()
