import io

from fgam._progress import progress


def test_logs_get_a_line_per_tenth_and_the_end():
    out = io.StringIO()
    items = list(progress(range(25), desc="job", stream=out))
    assert items == list(range(25))
    lines = out.getvalue().splitlines()
    assert len(lines) == 11
    assert lines[-1].startswith("job [" + "#" * 30 + "] 25/25")


def test_postfix_is_read_at_each_redraw():
    out = io.StringIO()
    post = {"loss": 1.0}
    for i in progress(range(10), desc="t", stream=out, postfix=post):
        post["loss"] = 1.0 / (i + 1)
    assert out.getvalue().splitlines()[-1].endswith("loss=0.1")


def test_disabled_prints_nothing():
    out = io.StringIO()
    assert list(progress([1, 2], stream=out, enabled=False)) == [1, 2]
    assert out.getvalue() == ""
