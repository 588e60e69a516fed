"""The robot cell's subcommands of ``fgam``: calibrate, calibrate-camera, serve, stats, review.

:func:`add_cell_commands` registers them on the ``fgam`` parser; each imports what it needs
when it runs, so ``fgam --help`` loads neither OpenCV's calibration nor FastAPI.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fgam._argtypes import non_negative_int, number_in, positive_float, positive_int
from fgam.errors import FgamError

__all__ = ["add_cell_commands"]

_port = number_in(int, 1, 65535, "a port")

_SERVE_MODULES = {"fastapi", "uvicorn", "starlette", "pydantic", "anyio", "h11"}


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from fgam._atomic import check_writable
    from fgam.calibration import CameraModel, fit_calibration, read_pairs

    check_writable(args.out)
    pixels, robot = read_pairs(args.pairs)
    camera = CameraModel.load(args.camera) if args.camera else None
    calib = fit_calibration(pixels, robot, camera=camera, ransac_mm=args.ransac_mm)
    print(f"{'pair':>4}  {'x px':>9} {'y px':>9}  {'X mm':>9} {'Y mm':>9}  {'error mm':>8}")
    for i, r in enumerate(calib.residuals, start=1):
        flag = "" if r.inlier else "  REJECTED by RANSAC"
        print(
            f"{i:>4}  {r.pixel[0]:9.2f} {r.pixel[1]:9.2f}  {r.robot[0]:9.3f} {r.robot[1]:9.3f}"
            f"  {r.error_mm:8.3f}{flag}"
        )
    n_in = sum(r.inlier for r in calib.residuals)
    lens = " (pixels undistorted with the camera model)" if camera is not None else ""
    print(f"RMS error of {n_in} of {len(calib.residuals)} pairs: {calib.rms_mm:.3f} mm{lens}")
    path = calib.save(args.out)
    print(f"calibration written to {path}")
    return 0


def _cmd_calibrate_camera(args: argparse.Namespace) -> int:
    from fgam._atomic import check_writable
    from fgam.calibration import calibrate_camera

    check_writable(args.out)
    model = calibrate_camera(args.images, args.board, args.square_mm)
    k, d = model.camera_matrix, model.dist_coeffs
    n = len(model.images_used) + len(model.images_without_board)
    print(f"board found on {len(model.images_used)} of {n} images")
    for name in model.images_without_board:
        print(f"  board not found: {name}")
    print(f"fx {k[0, 0]:.2f}  fy {k[1, 1]:.2f}  cx {k[0, 2]:.2f}  cy {k[1, 2]:.2f} px")
    print("distortion (k1 k2 p1 p2 k3): " + " ".join(f"{v:.5f}" for v in d[:5]))
    print(f"RMS reprojection error: {model.rms_px:.3f} px")
    path = model.save(args.out)
    print(f"camera model written to {path}")
    return 0


def _parse_calibration(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=CALIB.json, got {text!r}")
    return name, Path(path)


def _read_token(path: Path) -> str:
    """The token in the file at `path`: its one line, without the whitespace around it
    (the line end, LF or CRLF) or a UTF-8 byte order mark before it (Windows Notepad
    writes one).

    Raises
    ------
    FgamError
        A file that cannot be read, or a token shorter than 16 characters or with
        characters other than printable ASCII (no spaces): one the clients could not send.
    """
    try:
        token = path.read_text(encoding="utf-8-sig").strip()
    except OSError as exc:
        raise FgamError(f"token file {str(path)!r} cannot be read: {exc}") from None
    except UnicodeDecodeError as exc:
        raise FgamError(
            f"token file {str(path)!r} is not UTF-8 text (save it as ASCII): {exc}"
        ) from None
    if len(token) < 16 or any(c.isspace() for c in token):
        raise FgamError(
            f"token file {str(path)!r} must hold one token of at least 16 characters, no spaces"
        )
    odd = next((c for c in token if not 33 <= ord(c) <= 126), None)
    if odd is not None:
        raise FgamError(
            f"token file {str(path)!r}: the token holds {odd!r} (U+{ord(odd):04X}), which is "
            "not printable ASCII; use only letters, digits and ASCII punctuation"
        )
    return token


def _cmd_serve(args: argparse.Namespace) -> int:
    try:
        from fgam.serve.app import is_loopback, run_server
        from fgam.serve.memory import keep_freed_memory
        from fgam.serve.service import CellService, ServeConfig
    except ModuleNotFoundError as exc:
        if exc.name in _SERVE_MODULES:
            raise FgamError(
                f"needs {exc.name}; install the server extra with `pip install 'fgam[serve]'`"
            ) from None
        raise
    if not is_loopback(args.host) and args.token_file is None:
        raise FgamError(
            f"refusing to listen on {args.host} without a token: pass --token-file "
            "(or bind to 127.0.0.1)"
        )
    names = [name for name, _ in args.calibration]
    if len(set(names)) != len(names):
        raise FgamError("each --calibration needs its own station name")
    config = ServeConfig(
        model=args.model,
        calibrations=dict(args.calibration),
        db=args.db,
        keep=args.keep,
        keep_all=args.keep_all,
        keep_max_bytes=int(args.keep_max_mb * 1024 * 1024),
        image_dir=args.image_dir,
        token=_read_token(args.token_file) if args.token_file else None,
        max_body_bytes=int(args.max_body_mb * 1024 * 1024),
        workers=args.workers,
        queue=args.queue,
        threads=args.threads,
        durable=args.durable,
        retain_rows=args.retain_rows,
        retain_days=args.retain_days,
    )
    if args.keep_all and args.keep is None:
        raise FgamError("--keep-all needs --keep DIR")
    keep_freed_memory()  # request buffers reused, not faulted in afresh (glibc)
    service = CellService(config)
    tcp = None if args.no_tcp else args.tcp_port
    where = f"HTTP http://{args.host}:{args.port}" + (
        f", TCP {args.host}:{tcp}" if tcp is not None else ""
    )
    print(f"fgam serve: {where}, log {args.db}", flush=True)
    run_server(service, args.host, args.port, tcp)
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from fgam.serve.log import open_readonly
    from fgam.serve.stats import compute_stats, format_stats, parse_since

    since = parse_since(args.since) if args.since else None
    stats = compute_stats(open_readonly(args.db), since=since, window=args.window)
    print(json.dumps(stats, indent=2) if args.json else format_stats(stats))
    return 0


def _cmd_review(args: argparse.Namespace) -> int:
    from fgam.review import write_review
    from fgam.serve.stats import parse_since

    since = parse_since(args.since) if args.since else None
    summary = write_review(args.db, args.keep, args.out, since=since, limit=args.limit)
    print(
        f"{summary.images} alarm image(s) and {summary.annotations} candidate(s) -> {summary.coco}"
    )
    if summary.missing:
        print(f"{len(summary.missing)} alarm(s) whose image is no longer kept were left out")
    return 0


# The argparse types raise ArgumentTypeError on every bad value, so that argparse names
# the option ("argument --window: ..."), not the type function.


def add_cell_commands(sub: argparse._SubParsersAction) -> None:
    """Add calibrate, calibrate-camera, serve, stats and review to the ``fgam`` subparsers."""
    p = sub.add_parser("calibrate", help="fit the image-to-robot-plane homography (N-point)")
    p.add_argument("--pairs", type=Path, required=True, help="CSV of x,y (px),X,Y (mm) per mark")
    p.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    p.add_argument("--camera", type=Path, help="camera model from `fgam calibrate-camera`")
    p.add_argument(
        "--ransac-mm", type=positive_float, default=1.0, help="RANSAC threshold (default 1 mm)"
    )
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("calibrate-camera", help="fit the lens model on chessboard images")
    p.add_argument("--images", type=Path, required=True, help="folder of chessboard images")
    p.add_argument("--board", required=True, help="inner corners COLSxROWS, e.g. 9x6")
    p.add_argument("--square-mm", type=positive_float, required=True, help="square side, mm")
    p.add_argument("--out", type=Path, required=True, help="camera JSON to write")
    p.set_defaults(func=_cmd_calibrate_camera)

    p = sub.add_parser("serve", help="the cell server: HTTP API, TCP protocol, results log")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument(
        "--calibration",
        type=_parse_calibration,
        action="append",
        default=[],
        metavar="NAME=CALIB.json",
        help="a station and its calibration (repeat for several capture poses)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    p.add_argument("--port", type=_port, default=8080, help="HTTP port (default 8080)")
    p.add_argument("--tcp-port", type=_port, default=5020, help="TCP line protocol port (5020)")
    p.add_argument("--no-tcp", action="store_true", help="no TCP line protocol")
    p.add_argument("--db", type=Path, default=Path("results.sqlite"), help="results log")
    p.add_argument("--keep", type=Path, help="folder for the images of alarmed requests")
    p.add_argument("--keep-all", action="store_true", help="keep every image, not only alarms")
    p.add_argument(
        "--keep-max-mb", type=positive_float, default=2048.0, help="kept images cap (2048 MB)"
    )
    p.add_argument("--image-dir", type=Path, help="the folder TCP requests read images from")
    p.add_argument("--token-file", type=Path, help="bearer token; required off loopback")
    p.add_argument("--max-body-mb", type=positive_float, default=32.0, help="largest body (32 MB)")
    p.add_argument("--workers", type=positive_int, default=2, help="localizing threads (2)")
    p.add_argument(
        "--queue", type=non_negative_int, default=16, help="requests queued beyond them (16)"
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        help="onnxruntime threads per request (default: the physical cores over --workers)",
    )
    p.add_argument("--durable", action="store_true", help="fsync every row (power-cut safe)")
    p.add_argument(
        "--retain-rows",
        type=positive_int,
        metavar="N",
        help="keep the newest N rows of the log, delete older ones (default: all)",
    )
    p.add_argument(
        "--retain-days",
        type=positive_float,
        metavar="D",
        help="delete log rows older than D days (default: none)",
    )
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("stats", help="production statistics from a results log")
    p.add_argument("--db", type=Path, required=True, help="results log of `fgam serve`")
    p.add_argument("--since", help="30m, 2h, 1d, an ISO 8601 time or unix seconds")
    p.add_argument("--window", type=positive_int, default=1000, help="latency over last N")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_cmd_stats)

    p = sub.add_parser("review", help="alarm images and their candidates as COCO, to correct")
    p.add_argument("--db", type=Path, required=True, help="results log of `fgam serve`")
    p.add_argument("--keep", type=Path, required=True, help="the server's --keep folder")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--since", help="only alarms since: 30m, 2h, 1d, ISO 8601 or unix seconds")
    p.add_argument(
        "--limit", type=non_negative_int, default=0, help="at most this many, newest (0: all)"
    )
    p.set_defaults(func=_cmd_review)
