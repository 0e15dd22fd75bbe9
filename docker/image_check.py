"""Checks run inside the image: at build time (``--stage build``) and by docker/smoke.sh (``--stage final``).

build: exactly one OpenCV (the headless one), the whole stack imports, the bundled model is there (or a warning,
       an error with REQUIRE_MODEL=1).
final: the same, plus no compiler or build tool on PATH and not running as root.
Prints one ``image-check:`` line per check; exits 1 on the first failure.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import shutil
import sys
from pathlib import Path

BUILD_TOOLS = ("gcc", "cc", "c++", "g++", "clang", "ld", "as", "make")


def fail(message: str) -> None:
    print(f"image-check: FAIL {message}", flush=True)
    raise SystemExit(1)


def ok(message: str) -> None:
    print(f"image-check: ok   {message}", flush=True)


def check_opencv() -> None:
    names = sorted(d.metadata["Name"] for d in md.distributions() if d.metadata["Name"].lower().startswith("opencv"))
    if names != ["opencv-python-headless"]:
        fail(f"expected exactly one OpenCV distribution (opencv-python-headless), found {names}")
    import cv2

    ok(f"one OpenCV: opencv-python-headless {md.version('opencv-python-headless')} (cv2 {cv2.__version__})")


def check_imports() -> None:
    import torch

    import service.app  # noqa: F401
    from gsdt_core.evaluation import import_trackeval

    import_trackeval()  # as gsdt eval imports it: without TrackEval's BURST/pycocotools notice

    ok(f"imports: torch {torch.__version__}, gsdt {md.version('gsdt')}, trackeval {md.version('trackeval')}")
    from service.routers.docs import DocsAsset, assets_dir

    missing = [a.value for a in DocsAsset if not (assets_dir() / a.value).is_file()]
    if missing:
        fail(f"Swagger UI files missing from {assets_dir()}: {missing} (/docs would be blank)")
    ok(f"Swagger UI files for /docs: {assets_dir()}")


def check_model(required: bool) -> bool:
    from gsdt_core.weights import DEFAULT_WEIGHTS

    if DEFAULT_WEIGHTS.is_file():
        ok(f"bundled model: {DEFAULT_WEIGHTS} ({DEFAULT_WEIGHTS.stat().st_size / 1e6:.1f} MB)")
        check_calibration(DEFAULT_WEIGHTS)
        return True
    if required:
        fail(f"the bundled model {DEFAULT_WEIGHTS} is missing")
    print(f"image-check: WARN no bundled model at {DEFAULT_WEIGHTS}: the container needs GSDT_WEIGHTS", flush=True)
    return False


def check_calibration(weights: Path) -> None:
    """The bundled model's int8 artefact is in the image and fits its weights: without it the default precision
    (auto) would quietly run the float path, at about half the speed on a CPU."""
    from gsdt_core.models.checkpoint import load_checkpoint
    from gsdt_core.quantization import CalibrationError, default_calibration_path, load_calibration

    path = default_calibration_path(weights)
    try:
        model, _ = load_checkpoint(weights, map_location="cpu")
        load_calibration(path, model.backbone)
    except CalibrationError as exc:
        fail(f"the bundled model's int8 calibration: {exc}")
    ok(f"int8 calibration of the bundled model: {path} fits its weights (auto runs int8 on the CPU)")


def check_no_build_tools() -> None:
    found = {tool: shutil.which(tool) for tool in BUILD_TOOLS if shutil.which(tool)}
    if found:
        fail(f"build tools in the image: {found}")
    ok(f"no build tools on PATH ({', '.join(BUILD_TOOLS)})")


def check_user() -> None:
    uid = os.getuid()
    if uid == 0:
        fail("running as root")
    ok(f"runs as uid {uid}, gid {os.getgid()}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=("build", "final"), default="final")
    parser.add_argument("--require-model", action="store_true", default=os.environ.get("REQUIRE_MODEL") == "1")
    args = parser.parse_args(argv)
    check_opencv()
    check_imports()
    check_model(args.require_model)
    if args.stage == "final":
        check_no_build_tools()
        check_user()
    return 0


if __name__ == "__main__":
    sys.exit(main())
