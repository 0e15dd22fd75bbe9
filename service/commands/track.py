"""``gsdt track``: track a video, an image folder, a MOT sequence, a stream URL or a camera and write MOT rows.

The source is opened (its first frame read) and the outputs are checked before the model is loaded, so a wrong
URL, a missing camera, a result file that exists or a video codec this OpenCV cannot write fails in well under a
second, with exit code 2. Without ``-o`` the results go to a new run folder ``runs/track/exp``, ``exp2``, ...
(as Ultralytics names them), never over an earlier run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from gsdt_core.drawing import TRAIL_POINTS
from gsdt_core.io.video import DEFAULT_VIDEO_EXTENSION
from gsdt_core.precision import DEFAULT_PRECISION_MODE, PRECISION_MODES
from service.commands.counters import add_counter_flags, counters_from_args, format_totals
from service.commands.live import add_live_flags, check_live_flags, reconnected, say_on_stderr, sigterm_as_ctrl_c
from service.commands.thresholds import add_tracker_flags, tracker_options
from service.commands.unreadable import UnreadableFrames

if TYPE_CHECKING:
    from gsdt_core.counting import CounterSpec
    from gsdt_core.evaluation.report import EvalReport
    from gsdt_core.io.sources import FrameSource
    from gsdt_core.offline import TrackingSummary
    from gsdt_core.pipeline import Engine

AUTO = "auto"
MAX_TRAIL_POINTS = 1000  # a track's drawn path: bounded, as everything a long stream holds


def _trail_points(text: str) -> int:
    """``--trail N``: a whole number of frames, 0 to MAX_TRAIL_POINTS."""
    try:
        points = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of frames, got {text!r}") from None
    if not 0 <= points <= MAX_TRAIL_POINTS:
        raise argparse.ArgumentTypeError(f"expected 0 (no paths) to {MAX_TRAIL_POINTS} frames, got {points}")
    return points


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "track",
        help="track a video / image folder / MOT sequence / stream URL / camera, write MOT-format rows",
        description="Track SOURCE and write MOTChallenge rows frame,id,left,top,width,height,score,-1,-1,-1. "
        "Ctrl-C stops cleanly: the files hold every frame tracked so far.",
    )
    p.add_argument("source", nargs="+", help="video file, folder of images, MOT sequence folder (seqinfo.ini + "
                   "img1/), image files (frames/*.jpg: the frames of one sequence, in the order given; or the "
                   "pattern in quotes, natural order), stream URL (rtsp://, rtsps://, rtmp://, http://, https://) "
                   "or camera index (0, 1, ...); several files, folders or sequences (recordings/*.mp4) are "
                   "tracked one after another with the model loaded once, each into PROJECT/NAME[N]/<its name>.txt")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="MOT result file to write (default: PROJECT/NAME[N]/<source name>.txt, a new folder)")
    p.add_argument("--project", type=Path, default=Path("runs/track"),
                   help="where run folders go without -o (default runs/track)")
    p.add_argument("--name", default="exp", help="run folder name without -o: NAME, then NAME2, NAME3, ... "
                   "(default exp)")
    p.add_argument("--exist-ok", action="store_true",
                   help="overwrite an existing -o / --save-video file instead of refusing")
    p.add_argument("--weights", help="checkpoint (default: the bundled model)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: from the source, else 30)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--precision", default=DEFAULT_PRECISION_MODE, choices=list(PRECISION_MODES),
                   help=f"network precision (default {DEFAULT_PRECISION_MODE}, the service's GSDT_PRECISION default, "
                   "so that `gsdt stream` to a default server writes the same rows; auto: int8 on a CPU where the "
                   "weights have their calibration artefact, else bf16 with fp32 heads where the CPU/GPU runs bf16 "
                   "fast, else fp32; int8: the light backbone quantized, with the weights' "
                   "`gsdt quantize` artefact)")
    p.add_argument("--calibration", default=None, metavar="W.int8.pt",
                   help="int8 and auto: the calibration artefact (default: W.int8.pt beside the weights W.pt)")
    p.add_argument("--layer", type=int, default=None, help="heads of this GNN layer (default: the last; 0: pre-GNN)")
    add_tracker_flags(p)
    add_counter_flags(p)
    p.add_argument("--input-size", default=None, metavar="WxH|auto",
                   help="network input size (default auto: the model's, or smaller where the people are taller "
                   "than the model was trained on; see the model card's \"Input size\")")
    p.add_argument("--save-video", nargs="?", const=AUTO, default=None, metavar="OUT.webm",
                   help="also write a video with boxes and ids; the extension picks the codec: .webm VP8 (plays in "
                   "every browser; the default, next to the results), .mp4 H.264 (where this OpenCV can encode "
                   "it), .mkv VP8, .avi MJPG")
    p.add_argument("--save-crops", nargs="?", const=AUTO, default=None, metavar="DIR",
                   help="also write each track's best view, the crop of its highest-scoring box, as DIR/<track "
                   "id>.jpg when the track ends (default DIR: <results>_crops next to the results)")
    p.add_argument("--trail", type=_trail_points, default=TRAIL_POINTS, metavar="N",
                   help=f"in --save-video, draw each track's path (its feet) over its last N frames (default "
                   f"{TRAIL_POINTS}; 0: no paths)")
    p.add_argument("--save-json", nargs="?", const=AUTO, default=None, metavar="OUT.jsonl",
                   help="also write a JSON line per frame tracked, frames without tracks included: frame_index and "
                   "tracks (track_id, box x1,y1,x2,y2, score, state: the service's result fields); default path: "
                   "next to the results")
    p.add_argument("--eval", nargs="?", const=AUTO, default=None, metavar="GT",
                   help="score the result against ground truth (default: SOURCE/gt/gt.txt of a MOT sequence)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="stream/camera: seconds to wait for it to open, and for each frame (default 10)")
    add_live_flags(p, "track")
    p.add_argument("--vid-stride", type=_stride, default=1, metavar="N",
                   help="file, folder or sequence: track every N-th frame (1, 1+N, 1+2N, ...; rows keep the "
                   "source's frame numbers; the tracker runs at the source's rate / N; --eval scores those frames)")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(run=run)


def _stride(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {value}")
    return value


def strided_ground_truth(gt: Path, stride: int, folder: Path) -> Path:
    """``gt``'s rows of frames ``1, 1 + stride, ...`` only (the frames ``--vid-stride`` tracks), written to
    ``folder/gt.txt``: the frames in between would otherwise count as missed."""
    kept = [line for line in gt.read_text().splitlines()
            if line.strip() and (int(float(line.replace(",", " ").split()[0])) - 1) % stride == 0]
    out = folder / "gt.txt"
    out.write_text("\n".join(kept) + "\n")
    return out


def next_run_dir(project: Path, name: str) -> Path:
    """Create and return ``project/name``, or ``name2``, ``name3``, ... : the first that does not exist yet."""
    project.mkdir(parents=True, exist_ok=True)
    k = 1
    while True:
        candidate = project / (name if k == 1 else f"{name}{k}")
        try:
            candidate.mkdir()
            return candidate
        except FileExistsError:
            k += 1


def _refuse_existing(path: Path, what: str, exist_ok: bool) -> None:
    if path.exists() and not exist_ok:
        raise ValueError(f"{what} {path} exists already (an earlier run?): pass --exist-ok to overwrite it, or "
                         "leave -o out for a new run folder")


def _also_written(flag: str | None, results: Path, suffix: str, what: str, exist_ok: bool) -> Path | None:
    """Where an extra output flag (``--save-video``, ``--save-json``) writes: None without the flag, beside the
    results with ``suffix`` when it names no path (refused if there, as :func:`_refuse_existing`), else its path
    (checked before the source was opened)."""
    if flag is None:
        return None
    if flag != AUTO:
        return Path(flag)
    path = results.with_suffix(suffix)
    _refuse_existing(path, what, exist_ok)
    return path


def _ground_truth(args: argparse.Namespace, source: str | list[str]) -> Path | None:
    """What ``--eval`` scores ``source`` against (None without it), and the checks of the flags that depend on
    the source's kind; raises ValueError / FileNotFoundError, before anything is opened."""
    from gsdt_core.io.sources import SourceKind, source_kind

    kind = source_kind(source)
    if isinstance(source, list):
        source = f"{source[0]} and {len(source) - 1} more image files"  # what the messages below name
    gt: Path | None = None
    if args.eval is not None:
        if args.eval == AUTO and kind is not SourceKind.MOT_SEQUENCE:
            raise ValueError(f"--eval without GT needs a MOT sequence folder (SOURCE/gt/gt.txt); {source} is "
                             f"{kind.described}: give the ground truth, --eval GT")
        gt = Path(str(source)) / "gt" / "gt.txt" if args.eval == AUTO else Path(args.eval)
        if not gt.is_file():
            raise FileNotFoundError(f"--eval: expected a ground-truth file at {gt}, found none")
    if args.vid_stride > 1 and kind.live:
        raise ValueError(f"--vid-stride is for files, folders and sequences; {source} is {kind.described}, whose "
                         "frames come as they are made: --realtime tracks the newest of them instead")
    check_live_flags(args, source, kind)
    return gt


def _refuse_filled(folder: Path, exist_ok: bool) -> None:
    if folder.is_dir() and any(folder.iterdir()) and not exist_ok:
        raise ValueError(f"the crops folder {folder} holds files already (an earlier run?): pass --exist-ok to "
                         "write into it, or name another")
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"the crops folder {folder} is a file, not a folder")


def _crops_folder(flag: str | None, results: Path, exist_ok: bool) -> Path | None:
    """Where ``--save-crops`` writes: None without the flag, ``<results>_crops`` beside the results when it names
    no folder (refused if it holds files), else its folder (checked before the source was opened)."""
    if flag is None:
        return None
    if flag != AUTO:
        return Path(flag)
    folder = results.with_name(f"{results.stem}_crops")
    _refuse_filled(folder, exist_ok)
    return folder


def _extra_outputs(args: argparse.Namespace, results: Path) -> tuple[Path | None, Path | None, Path | None]:
    """The video, JSON lines and crops folder written beside ``results`` (each None without its flag)."""
    return (_also_written(args.save_video, results, DEFAULT_VIDEO_EXTENSION, "the video", args.exist_ok),
            _also_written(args.save_json, results, ".jsonl", "the JSON lines file", args.exist_ok),
            _crops_folder(args.save_crops, results, args.exist_ok))


def run(args: argparse.Namespace) -> int:
    from gsdt_core.io.sources import StridedSource, open_source
    from gsdt_core.io.video import check_video_output
    from service.commands.info import parse_input_size

    chosen = parse_input_size(args.input_size) if args.input_size else None
    size = chosen if isinstance(chosen, tuple) else None  # None: auto, each stream's own (the default)
    counters = counters_from_args(args)  # a --line / --zone that does not hold is refused before the source opens
    args.source = _videos_of_folders(args.source)
    source_arg = _image_files_together(args.source)
    if source_arg is None:
        return _run_many(args, size, counters)
    gt = _ground_truth(args, source_arg)
    if args.output is not None:
        _refuse_existing(args.output, "the result file", args.exist_ok)
    if args.save_json not in (None, AUTO):
        _refuse_existing(Path(args.save_json), "the JSON lines file", args.exist_ok)
    if args.save_crops not in (None, AUTO):
        _refuse_filled(Path(args.save_crops), args.exist_ok)
    if args.save_video not in (None, AUTO):
        _refuse_existing(Path(args.save_video), "the video", args.exist_ok)
        check_video_output(args.save_video)
    elif args.save_video == AUTO:
        check_video_output(f"video{DEFAULT_VIDEO_EXTENSION}")

    unreadable = UnreadableFrames("gsdt track")
    with open_source(source_arg, open_timeout_s=args.timeout, read_timeout_s=args.timeout,
                     latest_only=args.realtime, on_unreadable=unreadable, reconnect_s=args.reconnect,
                     on_reconnect=say_on_stderr("gsdt track")) as opened:
        source = StridedSource(opened, args.vid_stride) if args.vid_stride > 1 else opened
        if args.output is not None:
            output: Path = args.output
        else:
            output = next_run_dir(args.project, args.name) / f"{source.name}.txt"
        video, json_lines, crops = _extra_outputs(args, output)
        return _track(args, source, output, video, gt, size, json_lines, counters, crops=crops,
                      unreadable=unreadable)


def _videos_of_folders(sources: list[str]) -> list[str]:
    """``sources`` with each folder of recordings (video files, no images: ``gsdt track recordings/``) replaced by
    its videos, in natural order, which are then tracked one after another as several sources are."""
    from gsdt_core.io.sources import videos_in

    expanded: list[str] = []
    for source in sources:
        videos = videos_in(source)
        if videos:
            print(f"gsdt track: {source} holds {len(videos)} video file{'s' if len(videos) != 1 else ''}: each "
                  "tracked as a source of its own", file=sys.stderr)
        expanded.extend([str(v) for v in videos] or [source])
    return expanded


def _image_files_together(sources: list[str]) -> str | list[str] | None:
    """What ``gsdt track SOURCE ...`` tracks as one stream: the one source, or image files (``frames/*.jpg`` as the
    shell expands it), which are the frames of one sequence in the order given; None for several sources, each a
    stream of its own. Image files among other sources are refused."""
    from gsdt_core.io.sources import is_image_file

    if len(sources) == 1:
        return sources[0]
    others = [s for s in sources if not is_image_file(s)]
    if len(others) == len(sources):
        return None
    if others:
        raise ValueError(f"image files are the frames of one sequence, and {others[0]} was given with them: track it "
                         "in a run of its own, or give each sequence as its folder or a pattern in quotes "
                         "('frames/*.jpg')")
    return list(sources)


def _run_many(args: argparse.Namespace, size: tuple[int, int] | None, counters: tuple[CounterSpec, ...]) -> int:
    """Several files, folders or sequences, one after another into one new run folder with the model loaded
    once: each source's rows (and video, JSON lines) under its own name, each scored where ``--eval`` is given,
    and all of them together when there is more than one. Every source is opened and checked (and the names
    told apart) before the model loads; Ctrl-C stops the run, the sources tracked so far kept whole."""
    from gsdt_core.io.sources import StridedSource, open_source, source_kind
    from gsdt_core.io.video import check_video_output

    sources: list[str] = args.source
    for flag, value, what in (("-o", args.output, "file"), ("--save-video PATH", args.save_video, "file"),
                              ("--save-json PATH", args.save_json, "file"),
                              ("--save-crops DIR", args.save_crops, "folder")):
        if value is not None and value != AUTO:
            raise ValueError(f"{flag} names one {what}, and {len(sources)} sources were given: leave it out, and "
                             f"each source's {what} goes into the run folder under its own name (--project, --name)")
    if args.eval not in (None, AUTO):
        raise ValueError(f"--eval GT names one ground truth, and {len(sources)} sources were given: --eval alone "
                         "scores each MOT sequence against its own gt/gt.txt")
    live = [s for s in sources if source_kind(s).live]
    if live:
        raise ValueError(f"several sources are tracked one after another, and a stream or camera has no end to "
                         f"wait for ({live[0]} is {source_kind(live[0]).described}): track it on its own")
    if args.save_video == AUTO:
        check_video_output(f"video{DEFAULT_VIDEO_EXTENSION}")
    truths = [_ground_truth(args, s) for s in sources]
    names: dict[str, str] = {}
    for source in sources:  # each opened (its first frame read) and closed: a bad one fails before the model
        with open_source(source, open_timeout_s=args.timeout, read_timeout_s=args.timeout) as opened:
            if opened.name in names:
                raise ValueError(f"{names[opened.name]} and {source} would both write {opened.name}.txt: track "
                                 "them in separate runs (--name)")
            names[opened.name] = source
    run_dir = next_run_dir(args.project, args.name)
    engine, model = _load(args, size)
    print(f"gsdt track: {model}; {len(sources)} sources -> {run_dir}", file=sys.stderr)
    for k, (source, gt) in enumerate(zip(sources, truths, strict=True), start=1):
        unreadable = UnreadableFrames("gsdt track")
        with open_source(source, open_timeout_s=args.timeout, read_timeout_s=args.timeout,
                         on_unreadable=unreadable) as opened:
            print(f"gsdt track: [{k}/{len(sources)}] {source}", file=sys.stderr)
            frames = StridedSource(opened, args.vid_stride) if args.vid_stride > 1 else opened
            output = run_dir / f"{opened.name}.txt"
            video, json_lines, crops = _extra_outputs(args, output)
            code = _track(args, frames, output, video, gt, size, json_lines, counters, engine=engine, crops=crops,
                          unreadable=unreadable)
        if code != 0:
            print(f"gsdt track: stopped at source {k} of {len(sources)}; the results of those before it are whole "
                  f"in {run_dir}", file=sys.stderr)
            return code
    if args.eval is not None:
        print(f"gsdt track: all {len(sources)} sequences together:")
        print(_evaluate_together([(name, Path(source)) for name, source in names.items()], run_dir,
                                 args.vid_stride).format_table())
    return 0


def _evaluate_together(sequences: list[tuple[str, Path]], run_dir: Path, stride: int) -> EvalReport:
    """TrackEval over every ``(name, MOT sequence folder)`` of a run at once (its rows ``run_dir/<name>.txt``):
    the per-sequence table and the combined row, each sequence scored on the frames tracked (``--vid-stride``)."""
    from gsdt_core.evaluation import evaluate

    with tempfile.TemporaryDirectory() as folder:
        for name, sequence in sequences:
            (Path(folder) / name / "gt").mkdir(parents=True)
            shutil.copy(sequence / "seqinfo.ini", Path(folder) / name / "seqinfo.ini")
            gt = sequence / "gt" / "gt.txt"
            if stride > 1:
                strided_ground_truth(gt, stride, Path(folder) / name / "gt")
            else:
                shutil.copy(gt, Path(folder) / name / "gt" / "gt.txt")
        return evaluate(folder, run_dir)


def format_stages(summary: TrackingSummary) -> str:
    """Where a frame's time went, as the means of ``summary.stage_ms``: the step's stages that took 0.05 ms or
    more, and the time outside the step (the source, the files)."""
    from gsdt_core.offline import STEP_STAGES

    stages = ", ".join(f"{name} {summary.stage_ms[key]:.1f}" for key, name in STEP_STAGES.items()
                       if summary.stage_ms.get(key, 0.0) >= 0.05)
    frame_ms = summary.seconds * 1e3 / summary.frames if summary.frames else 0.0
    return (f"ms a frame (mean): {frame_ms:.1f} = step {summary.stage_ms['step']:.1f} ({stages}) + reading the "
            f"source and writing the files {summary.other_ms:.1f}")


def _load(args: argparse.Namespace, size: tuple[int, int] | None) -> tuple[Engine, str]:
    """The model, loaded as ``gsdt_core.track`` loads it (the fused or int8 network built and oneDNN's primitives
    created on throwaway streams before the first frame, as the service does at start-up, so that frames/s is the
    tracking rate and not the start-up), and the line that says what it is."""
    from gsdt_core.python_api import load_engine
    from gsdt_core.sizes import AUTO_SIZE

    start = time.perf_counter()
    engine = load_engine(args.weights, device=args.device, precision=args.precision, input_size=size or AUTO_SIZE,
                         calibration=args.calibration)
    return engine, (f"model {engine.weights_description}; input {engine.config.input_width}x"
                    f"{engine.config.input_height}, precision {engine.precision_mode}, device {engine.device} "
                    f"(ready in {time.perf_counter() - start:.1f} s)")


def _track(args: argparse.Namespace, source: FrameSource, output: Path, video: Path | None, gt: Path | None,
           size: tuple[int, int] | None, json_lines: Path | None = None,
           counters: tuple[CounterSpec, ...] = (), engine: Engine | None = None, crops: Path | None = None,
           unreadable: UnreadableFrames | None = None) -> int:
    """Track ``source`` into ``output`` (and ``video``, ``json_lines``, ``crops``) counting on ``counters``, print
    where, score against ``gt``; with the model ``engine``, or loaded here (``size``: its fixed input, None: auto);
    ``unreadable``: the frames the source skipped, said in the summary.

    Returns the exit code: 0, or 130 when Ctrl-C stopped a source that has an end (a live one ends so)."""
    from gsdt_core.io.sources import LiveSource, tracked_fps
    from gsdt_core.offline import track_source
    from gsdt_core.pipeline import StreamOptions

    live = source.live
    described = f"source {source!r}{' (live: Ctrl-C stops)' if live else ''}"
    if engine is None:
        engine, model = _load(args, size)
        described = f"{model}; {described}"
    print(f"gsdt track: {described}", file=sys.stderr)
    stride = args.vid_stride
    options = StreamOptions(fps=tracked_fps(source, args.fps), layer=args.layer, **tracker_options(args),
                            counters=counters)
    with sigterm_as_ctrl_c():
        summary = track_source(engine, source, output, options, video, progress=not args.quiet,
                               stop_on_interrupt=True, save_json=json_lines, trail_points=args.trail,
                               save_crops=crops)
    if summary.interrupted:
        print(f"gsdt track: stopped (Ctrl-C or SIGTERM) after {summary.frames} frames; the files hold every frame "
              "tracked", file=sys.stderr)
    skipped = source.skipped if isinstance(source, LiveSource) and source.latest_only else None
    reconnects = source.reconnects if isinstance(source, LiveSource) else 0
    cut = source.ended_early() if not summary.interrupted else None
    if cut is not None:
        print(f"gsdt track: warning: {cut}", file=sys.stderr)
    if summary.input_size_chosen_at is not None and summary.input_size is not None:
        w, h = summary.input_size
        print(f"gsdt track: input size auto: {w}x{h} from frame {summary.input_size_chosen_at} on (the median "
              "height of the first people: tracked, or seen whole at the smallest size)", file=sys.stderr)
    tracked = f"{summary.frames} frames" + (f" (1 in {stride}: {summary.fps * stride:.1f} source frames/s)"
                                            if stride > 1 else "")
    print(f"gsdt track: {tracked}, {summary.rows} rows, {summary.unique_ids} ids, "
          f"{summary.fps:.2f} frames/s" + (f"; {skipped} stale frames skipped (--realtime)" if skipped is not None
                                           else "") + (unreadable.summary() if unreadable is not None else "")
          + reconnected(reconnects)
          + (f"; the frames changed size {summary.size_changes} time{'s' if summary.size_changes != 1 else ''} "
             "(tracks started again)" if summary.size_changes else ""),
          file=sys.stderr)
    if summary.stage_ms:
        print(f"gsdt track: {format_stages(summary)}", file=sys.stderr)
    for line in format_totals(summary.counts):
        print(f"gsdt track: {line}", file=sys.stderr)
    print(f"gsdt track: results -> {output}", file=sys.stderr)
    if json_lines is not None:
        print(f"gsdt track: JSON lines -> {json_lines}", file=sys.stderr)
    if crops is not None:
        print(f"gsdt track: {summary.crops} tracks' best views -> {crops}", file=sys.stderr)
    if video is not None:
        print(f"gsdt track: video -> {video}", file=sys.stderr)
    if gt is not None and not summary.interrupted:
        from gsdt_core.evaluation import evaluate

        if stride > 1:
            with tempfile.TemporaryDirectory() as folder:
                report = evaluate(strided_ground_truth(gt, stride, Path(folder)), output)
        else:
            report = evaluate(gt, output)
        print(report.format_table())
    return 130 if summary.interrupted and not live else 0
