"""The token file of ``fgam serve``: as Windows editors save it, and tokens no client can send."""

import subprocess
import sys

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from _serve import LineClient, Server, encode, free_port, post_image, scene_images  # noqa: E402

TOKEN = "s3cret-token-0123456789"


def test_a_token_saved_with_a_bom_and_crlf_authenticates(tmp_path):
    # Windows Notepad's "UTF-8 with BOM", with a Windows line end.
    (tmp_path / "token").write_bytes(b"\xef\xbb\xbf" + TOKEN.encode() + b"\r\n")
    server = Server(tmp_path, "--token-file", str(tmp_path / "token")).start()
    try:
        status, _, body = post_image(server.port, encode(scene_images(1)[0], ".png"), token=TOKEN)
        assert status == 200 and body["ok"], body
        client = LineClient(server.tcp_port, timeout=30)
        try:
            assert client.send(f"AUTH {TOKEN}") == "OK\r\n"
            assert client.send("PING") == "OK\r\n"
        finally:
            client.close()
    finally:
        server.stop()


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("tökenabcdefghijklmnopq\n".encode(), "holds 'ö' (U+00F6), which is not printable ASCII"),
        (b"token\x7fabcdefghijklmnop\n", "holds '\\x7f' (U+007F), which is not printable ASCII"),
        ((TOKEN + "\r\n").encode("utf-16"), "is not UTF-8 text (save it as ASCII)"),
    ],
    ids=["non-ascii", "control", "utf-16"],
)
def test_a_token_no_client_can_send_is_refused_at_start(tmp_path, content, problem):
    (tmp_path / "token").write_bytes(content)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "fgam.cli",
            "serve",
            "--token-file",
            str(tmp_path / "token"),
            "--db",
            "x.sqlite",
            "--port",
            str(free_port()),
            "--no-tcp",
        ],
        capture_output=True,
        text=True,
        timeout=30,  # with the token accepted, the server would start and go on serving
        cwd=tmp_path,
    )
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(err) == 1, out.stderr
    assert err[0].startswith("fgam serve: error: token file ") and problem in err[0], err[0]
    assert not (tmp_path / "x.sqlite").exists()
