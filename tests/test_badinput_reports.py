"""Bad input to the commands that read a results log or write a report: one clear error,
nothing half-written (stats, review, evaluate, split)."""

import json
import re
import shutil
import sqlite3
import time

import cv2
import numpy as np
import pytest

from fgam.cli import main
from fgam.dataset import Annotation, Dataset, ImageRecord, load_coco
from fgam.errors import DatasetError, FgamError, InvalidOutput
from fgam.evaluate import _write_report, evaluate, failure_overlay_names
from fgam.review import write_review
from fgam.serve.log import Record, ResultsLog, open_readonly, query_rows
from fgam.serve.stats import compute_stats

GOOD_RESULT = {
    "image_size": [40, 50],
    "points": [],
    "rejected": [
        {
            "box": [1, 2, 10, 12],
            "confidence": 0.5,
            "x": 5.0,
            "y": 6.0,
            "score": 0.7,
            "reasons": ["ncc_floor"],
        }
    ],
}


def _kept(keep, i):
    """A kept image named as the server's store names them; returns its name."""
    keep.mkdir(exist_ok=True)
    name = f"{i:064x}.png"
    cv2.imwrite(str(keep / name), np.full((40, 50), i, np.uint8))
    return name


def _alarm(log, kept, result):
    return log.insert(
        Record(time.time(), "http", "alarm", 200, message="few ROIs", kept=kept, result=result)
    )


def _not_a_log(tmp_path, kind):
    path = tmp_path / f"{kind}.sqlite"
    if kind == "text":
        path.write_text("station,ok\nA,1\n" * 50)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "other":
        with sqlite3.connect(path) as conn:
            conn.execute("CREATE TABLE things (x)")
        conn.close()
    else:  # a real log cut in half: its first pages read, the rest are gone
        full = tmp_path / "full.sqlite"
        log = ResultsLog(full)
        for i in range(300):
            log.insert(Record(1000.0 + i, "http", "alarm", 200, message="m" * 200, kept="k"))
        log.close()
        data = full.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


NOT_A_LOG = {
    "text": "file is not a database",
    "empty": "is not an fgam results log (an empty file)",
    "other": "is not an fgam results log (a database with no results table; a copy",
    "truncated": "malformed",
}


@pytest.mark.parametrize("kind", sorted(NOT_A_LOG))
def test_a_file_that_is_not_a_results_log_is_one_error_naming_it(tmp_path, capsys, kind):
    path = _not_a_log(tmp_path, kind)
    says = re.escape(NOT_A_LOG[kind])
    with pytest.raises(FgamError, match=says) as exc:
        compute_stats(open_readonly(path))
    assert str(path) in str(exc.value)
    with pytest.raises(FgamError, match=says):
        query_rows(open_readonly(path), limit=0)
    out = tmp_path / "review"
    keep = tmp_path / "kept"
    keep.mkdir()
    for argv in (
        ["stats", "--db", str(path)],
        ["review", "--db", str(path), "--keep", str(keep), "--out", str(out)],
    ):
        code = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert NOT_A_LOG[kind] in err[0] and str(path) in err[0]
    assert not out.exists()


def test_a_results_table_of_another_shape_is_not_a_log(tmp_path):
    path = tmp_path / "r.sqlite"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE results (id INTEGER PRIMARY KEY, time REAL)")
    conn.close()
    with pytest.raises(FgamError, match="results table lacks the column"):
        open_readonly(path)


def test_a_logged_json_column_that_is_not_json_names_the_record(tmp_path):
    log = ResultsLog(tmp_path / "r.sqlite")
    rid = _alarm(log, None, GOOD_RESULT)
    log.close()
    with sqlite3.connect(tmp_path / "r.sqlite") as conn:
        conn.execute("UPDATE results SET result = '{cut' WHERE id = ?", (rid,))
    conn.close()
    with pytest.raises(FgamError, match=f"record {rid}: result is not valid JSON"):
        query_rows(open_readonly(tmp_path / "r.sqlite"))


@pytest.mark.parametrize(
    "bad, problem",
    [
        ({"points": [], "rejected": []}, "no valid image_size"),
        ({**GOOD_RESULT, "image_size": [40]}, "no valid image_size"),
        ({**GOOD_RESULT, "rejected": None}, "no rejected list"),
        (
            {**GOOD_RESULT, "points": [{"box": [1, 2]}]},
            r"points\[0\] of its result has no valid box",
        ),
        ("not an object", "not a JSON object"),
    ],
)
def test_review_refuses_a_malformed_alarm_and_writes_nothing(tmp_path, capsys, bad, problem):
    keep = tmp_path / "kept"
    log = ResultsLog(tmp_path / "r.sqlite")
    _alarm(log, _kept(keep, 1), GOOD_RESULT)  # copied first, were nothing checked
    bad_id = _alarm(log, _kept(keep, 2), bad)
    log.close()
    out = tmp_path / "review"
    with pytest.raises(FgamError, match=f"alarm record {bad_id}: .*{problem}"):
        write_review(tmp_path / "r.sqlite", keep, out)
    assert not out.exists()
    argv = ["review", "--db", str(tmp_path / "r.sqlite"), "--keep", str(keep), "--out", str(out)]
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"alarm record {bad_id}" in err[0]
    assert not out.exists()


def test_review_of_good_records_copies_each_image_once(tmp_path):
    keep = tmp_path / "kept"
    log = ResultsLog(tmp_path / "r.sqlite")
    first, second = _kept(keep, 1), _kept(keep, 2)
    ids = [_alarm(log, first, GOOD_RESULT), _alarm(log, second, GOOD_RESULT)]
    ids.append(_alarm(log, first, GOOD_RESULT))  # the first image alarms again
    ids.append(_alarm(log, f"{3:064x}.png", GOOD_RESULT))  # no longer kept
    log.close()
    summary = write_review(tmp_path / "r.sqlite", keep, tmp_path / "review")
    assert (summary.images, summary.annotations, summary.missing) == (2, 2, [ids[3]])
    data = load_coco(summary.coco)
    assert [r.file_name for r in data.images] == [f"images/{first}", f"images/{second}"]
    assert (data.path(data.images[0])).read_bytes() == (keep / first).read_bytes()
    assert sorted(p.name for p in (tmp_path / "review" / "images").iterdir()) == [first, second]
    info = json.loads(summary.coco.read_text())["info"]
    assert info["records"][2] == {"image_id": 1, "record_id": ids[2], "repeat": True}


def test_review_checks_its_output_before_reading_the_log(tmp_path, capsys):
    keep = tmp_path / "kept"
    keep.mkdir()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # The log does not exist either: the output's error must come first.
    with pytest.raises(InvalidOutput, match="exists and is not a directory"):
        write_review(tmp_path / "absent.sqlite", keep, blocker)
    (tmp_path / "out" / "review.json").mkdir(parents=True)
    argv = ["review", "--db", str(tmp_path / "absent.sqlite"), "--keep", str(keep)]
    code = main([*argv, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "review.json' exists and is not a file" in err[0]


@pytest.fixture
def small_coco(tmp_path):
    data = tmp_path / "synth"
    assert main(["synth", "--out", str(data), "--n", "3", "--size", "400x400"]) == 0
    return data / "annotations.json"


def test_evaluate_refuses_an_empty_dataset_and_writes_no_report(tmp_path, capsys, small_coco):
    coco = json.loads(small_coco.read_text())
    empty = tmp_path / "noimages.json"
    empty.write_text(json.dumps({**coco, "images": [], "annotations": []}))
    capsys.readouterr()
    report = tmp_path / "rep0"
    code = main(["evaluate", "--data", str(empty), "--report", str(report)])
    err = capsys.readouterr().err
    assert code == 2 and "noimages.json lists no images" in err and "Traceback" not in err
    assert not report.exists()
    with pytest.raises(DatasetError, match="lists no images"):
        evaluate(load_coco(empty), None, report=report)  # refused before the model is used
    assert not report.exists()
    # No FGAM row: the tables are written, no overlay is.
    _write_report(report, [], load_coco(empty), [], [], 7.0)
    assert sorted(p.name for p in report.iterdir()) == ["misses.json", "table.json", "table.md"]


def test_evaluate_checks_every_report_path_before_the_work(tmp_path, capsys):
    report = tmp_path / "report"
    (report / "table.json").mkdir(parents=True)
    code = main(["evaluate", "--data", str(tmp_path / "absent.json"), "--report", str(report)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "table.json' exists and is not a file" in err[0]
    shutil.rmtree(report)
    report.mkdir()
    (report / "failures").write_text("")
    code = main(["evaluate", "--data", str(tmp_path / "absent.json"), "--report", str(report)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "failures' exists and is not a directory" in err[0]


def test_failure_overlay_names_are_readable_and_distinct():
    names = failure_overlay_names(
        ["a/x.png", "b/x.png", "x.bmp", "x.png", "../imgs/y.PNG", "a__x.png", "A/X.png"]
    )
    assert names == {
        "a/x.png": "a__x.png",
        "b/x.png": "b__x.png",
        "x.bmp": "x.bmp.png",
        "x.png": "x.png",
        "../imgs/y.PNG": "imgs__y.png",
        "a__x.png": "a__x~2.png",  # its own name is taken
        "A/X.png": "A__X~3.png",  # on a case-blind disk, "a__x.png" and "~2" are
    }


def test_two_failing_images_of_one_name_get_two_overlays(tmp_path, localizer):
    records = []
    for i, folder in enumerate(("a", "b"), start=1):
        (tmp_path / folder).mkdir()
        image = np.full((400, 400), 60 * i, np.uint8)  # blank: no tip is found, both fail
        cv2.imwrite(str(tmp_path / folder / "x.png"), image)
        ann = Annotation(i, i, 1, (180.0, 180.0, 40.0, 40.0), (200.0, 200.0))
        records.append(ImageRecord(i, f"{folder}/x.png", 400, 400, (ann,)))
    dataset = Dataset(tmp_path, records, [{"id": 1, "name": "joint"}])
    report = tmp_path / "report"
    rows = evaluate(dataset, localizer, references=False, report=report, show_progress=False)
    assert rows[-1].model == "FGAM" and rows[-1].failures == ["a/x.png", "b/x.png"]
    overlays = sorted(p.name for p in (report / "failures").iterdir())
    assert overlays == ["a__x.png", "b__x.png"]
    # Each overlay is drawn on its own image (the two are of different greys).
    greys = [int(np.median(cv2.imread(str(report / "failures" / n), 0))) for n in overlays]
    assert greys == [60, 120]


def test_split_checks_both_outputs_before_writing_either(tmp_path, capsys, small_coco):
    capsys.readouterr()
    regular = tmp_path / "some_regular_file"
    regular.write_text("")
    out_train = tmp_path / "out2" / "tr.json"
    code = main(
        ["split", str(small_coco), "--test", "1", "--out-train", str(out_train)]
        + ["--out-test", str(regular / "te.json")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is not a directory" in err[0]
    assert not (tmp_path / "out2").exists()
    empty = tmp_path / "emptydir"
    empty.mkdir()
    code = main(["split", str(small_coco), "--test", "1", "--out-train", str(empty)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "'" + str(empty) + "' exists and is not a file" in err[0]
    assert (
        list(empty.iterdir()) == [] and not (small_coco.parent / "annotations-test.json").exists()
    )


@pytest.mark.parametrize(
    "argv, says",
    [
        (["split", "d.json", "--test", "1", "--seed", "-3"], "argument --seed: must be >= 0"),
        (["split", "d.json", "--test", "x"], "argument --test: must be an integer >= 1, got 'x'"),
        (["split", "d.json", "--test", "1e3"], "argument --test: must be an integer >= 1"),
        (["evaluate", "--data", "d.json", "--tol", "abc"], "argument --tol: must be a positive"),
        (["synth", "--out", "o", "--seed", "1.5"], "argument --seed: must be an integer >= 0"),
    ],
)
def test_a_bad_option_value_names_the_option(capsys, argv, says):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and says in err and "invalid" not in err
