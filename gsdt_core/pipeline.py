"""The per-stream step (paper Section III-E), batched over streams.

For every frame t of a stream: letterbox -> backbone -> graph with the stream's cached tracklet node features
(cropped from frame t-1's map) -> GNN -> heads of the chosen layer -> decode -> associate -> update tracks ->
crop and cache the new tracklet node features from frame t's map. Nothing else of frame t-1 is kept: no second
backbone pass, no stored feature map. The model holds no stream state and is shared by every stream; a
``StreamState`` holds all that a stream needs and serialises to bytes.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import msgpack
import numpy as np
import torch

from gsdt_core.camera_motion import CameraMotion
from gsdt_core.config import ModelConfig
from gsdt_core.counting import CounterSpec, CounterTotals, Crossing, StreamCounters, check_counters
from gsdt_core.decode import DecodedDetections
from gsdt_core.fastpath import build_inference_net, detect, layer_features, letterbox_into
from gsdt_core.input_sizer import DEFAULT_MAX_PERSON_HEIGHT, InputSizer, size_rungs
from gsdt_core.letterbox import Letterbox, PreparedFrame, check_bgr, letterbox_image, prepare_frame
from gsdt_core.models.backbones.base import TappedBackbone
from gsdt_core.models.checkpoint import load_checkpoint
from gsdt_core.models.factory import build_model
from gsdt_core.models.fingerprint import state_fingerprint
from gsdt_core.models.gsdt import GSDT, TrackletBatch
from gsdt_core.models.person_prior import box_prior
from gsdt_core.precision import Precision, autocast_context, resolve_precision
from gsdt_core.quantization import (
    Calibration,
    Int8BackboneByShape,
    calibration_for,
    int8_backbone,
    load_calibration,
)
from gsdt_core.scene_anchor import SceneAnchor
from gsdt_core.sizes import AUTO_SIZE
from gsdt_core.tracking import Tracker, TrackerConfig, TrackState
from gsdt_core.tracking.boxes import warp_boxes
from gsdt_core.transfer import to_device
from gsdt_core.weights import default_weights_path

STATE_FORMAT = "gsdt-stream-v1"
FIXED_OPTIONS = ("fps", "layer", "input_size", "top_k")  # what a stream keeps for its life (Engine.reconfigure)
PAPER_DET_THRESH = 0.4  # the paper: a new track from a detection scoring above 0.4


# The tracker thresholds a checkpoint may choose (ModelConfig.extras["tracker"]) and a stream may override.
TRACKER_KEYS: tuple[str, ...] = ("det_thresh", "high_thresh", "new_track_thresh", "part_height_ratio",
                                 "part_containment", "part_similarity")
_THRESHOLD_ORDER = ("det_thresh", "high_thresh", "new_track_thresh")
# The person prior's threshold (a model with ``PersonPrior``): stored beside the tracker's, not a tracker setting.
PRIOR_KEY = "prior_thresh"
# Every threshold a checkpoint's extras["tracker"] may store, and a grid (gsdt tune) may name.
STORED_THRESHOLD_KEYS: tuple[str, ...] = (*TRACKER_KEYS, PRIOR_KEY)
MIN_INPUT_SIDE, MAX_INPUT_SIDE = 64, 2048  # a stream's network input, pixels a side (multiples of 32)


def model_tracker_defaults(extras: dict) -> dict[str, float]:
    """The tracker thresholds a checkpoint's ``ModelConfig.extras`` chose, every one of :data:`TRACKER_KEYS`.

    ``extras["tracker"]`` (written by ``gsdt tune``) holds any of them; what it lacks comes from
    ``extras["det_thresh"]`` (older checkpoints: the one threshold chosen at training), else the paper's 0.4;
    ``high_thresh`` and ``new_track_thresh`` default to the threshold below them (one band: every kept detection
    may start a track, as before the two bands), part suppression to off (``part_height_ratio`` 0).

    Raises:
        ValueError: ``extras["tracker"]`` is not a map of known names to numbers.
    """
    stored = extras.get("tracker", {})
    if not isinstance(stored, dict):
        raise ValueError(f"checkpoint extras: expected 'tracker' as a map, got {type(stored).__name__}")
    unknown = sorted(set(stored) - set(STORED_THRESHOLD_KEYS))
    if unknown:
        raise ValueError(f"checkpoint extras['tracker']: unknown settings {unknown}; expected a subset of "
                         f"{list(STORED_THRESHOLD_KEYS)}")
    for key, value in stored.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"checkpoint extras['tracker'][{key!r}]: expected a number, got {value!r}")
    det = float(stored.get("det_thresh", extras.get("det_thresh", PAPER_DET_THRESH)))
    high = float(stored.get("high_thresh", det))
    values = {
        "det_thresh": det,
        "high_thresh": high,
        "new_track_thresh": float(stored.get("new_track_thresh", high)),
        "part_height_ratio": float(stored.get("part_height_ratio", 0.0)),
        "part_containment": float(stored.get("part_containment", TrackerConfig.part_containment)),
        "part_similarity": float(stored.get("part_similarity", TrackerConfig.part_similarity)),
    }
    checked: dict[str, Any] = dict(values)
    TrackerConfig(**checked)  # the same checks as a stream's: ordered, in range
    return values


def model_prior_thresh(extras: dict) -> float:
    """The person-prior threshold a checkpoint's ``extras["tracker"]`` chose (``prior_thresh``), else 0 (off).

    Raises:
        ValueError: not a number in [0, 1].
    """
    stored = extras.get("tracker", {})
    value = stored.get(PRIOR_KEY, 0.0) if isinstance(stored, dict) else 0.0
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"checkpoint extras['tracker'][{PRIOR_KEY!r}]: expected a number in [0, 1], got {value!r}")
    return float(value)


@dataclass(frozen=True)
class StreamOptions:
    """Per-stream settings. A threshold left None takes the model's (:func:`model_tracker_defaults`).

    Attributes:
        fps: the stream's frame rate (scales how long a lost track is kept).
        layer: heads of which layer to read (None: the last GNN layer; 0: the pre-GNN heads).
        det_thresh: the low threshold: detections at or below this score are dropped before the tracker.
        high_thresh: detections scoring at least this are high (embedding + Kalman matching, may start tracks);
            those between ``det_thresh`` and it only continue tracks tracked in the previous frame (by IoU).
        new_track_thresh: a high detection starts a track only when it scores at least this.
        part_height_ratio, part_containment, part_similarity: part-box suppression (a head or legs box inside a
            higher-scoring body box is dropped before association; ``part_height_ratio`` 0: off); see
            :class:`~gsdt_core.tracking.TrackerConfig`.
        embedding_thresh: stage-1 (embedding + motion) match threshold.
        iou_thresh: stage-2 IoU-distance match threshold (high and low detections).
        max_lost_seconds: how long a lost track is kept (default: 30 frames at 30 fps = 1 s).
        top_k: peaks decoded per frame.
        prior_thresh: a detection whose person prior (the model's ``PersonPrior``, :func:`box_prior` at its box)
            is below this is dropped before the tracker; 0: off. None: the model's (0 for a model without one,
            which refuses a value above 0).
        input_size: the network input ``(width, height)`` this stream's frames are letterboxed to, multiples of
            32; ``"auto"``: start at the engine's and move once to a smaller one if the stream's people are
            taller than the model was trained on (:mod:`gsdt_core.input_sizer`); None: the engine's policy
            (``Engine.auto_input_size``: ``"auto"``, else the engine's size). Streams of different sizes in one
            batch run as one forward per size. See the model card's "Input size": 512x384 suits near-field
            cameras (people above ~150 px) and runs ~1.5x faster than the default 768x576.
        counters: lines and zones to count the stream's tracks on (:mod:`gsdt_core.counting`; names unique, at
            most 16); each is a ``CounterSpec`` or its ``to_dict()`` mapping.
        camera_motion: follow the camera's own motion (:mod:`gsdt_core.camera_motion`): each frame, how the
            whole image moved since the previous one is estimated and the tracks and their graph windows moved
            with it before matching; for a panning, shaking or carried camera (off: a fixed camera, ~3 ms a
            frame saved).

    Unset thresholds are resolved against set ones (:meth:`resolve`): a stream that sets only ``det_thresh``
    above the model's ``high_thresh`` gets ``high_thresh = new_track_thresh = det_thresh``, and so on; set
    thresholds out of order (``det_thresh > high_thresh``) are an error.
    """

    fps: float = 30.0
    layer: int | None = None
    det_thresh: float | None = None
    embedding_thresh: float = 0.7
    iou_thresh: float = 0.5
    max_lost_seconds: float | None = None
    top_k: int = 128
    high_thresh: float | None = None
    new_track_thresh: float | None = None
    part_height_ratio: float | None = None
    part_containment: float | None = None
    part_similarity: float | None = None
    prior_thresh: float | None = None
    input_size: tuple[int, int] | str | None = None
    counters: tuple[CounterSpec, ...] = ()
    camera_motion: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "counters", check_counters(
            [c if isinstance(c, CounterSpec) else CounterSpec.from_dict(c) for c in self.counters]))
        if isinstance(self.input_size, str):
            if self.input_size.strip().lower() != AUTO_SIZE:
                raise ValueError(f"input_size must be (width, height) or 'auto', got {self.input_size!r}")
            object.__setattr__(self, "input_size", AUTO_SIZE)
        elif self.input_size is not None:
            size = tuple(self.input_size)
            if len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in size) \
                    or not all(MIN_INPUT_SIDE <= v <= MAX_INPUT_SIDE and v % 32 == 0 for v in size):
                raise ValueError(f"input_size must be (width, height), each a multiple of 32 in "
                                 f"{MIN_INPUT_SIDE}..{MAX_INPUT_SIDE}, got {self.input_size!r}")
            object.__setattr__(self, "input_size", size)  # a list (JSON, a snapshot) becomes the tuple
        if not isinstance(self.camera_motion, bool):
            raise ValueError(f"camera_motion must be true or false, got {self.camera_motion!r}")
        if not (0.0 < self.fps <= 1000.0):
            raise ValueError(f"fps must be in (0, 1000], got {self.fps}")
        if self.max_lost_seconds is not None and not 0 <= self.max_lost_seconds <= 3600:
            raise ValueError(f"max_lost_seconds must be in [0, 3600], got {self.max_lost_seconds}")
        if not 1 <= self.top_k <= 1024:
            raise ValueError(f"top_k must be in 1..1024, got {self.top_k}")
        if self.prior_thresh is not None and not 0.0 <= self.prior_thresh <= 1.0:
            raise ValueError(f"prior_thresh must be in [0, 1], got {self.prior_thresh}")
        given = [(name, getattr(self, name)) for name in _THRESHOLD_ORDER if getattr(self, name) is not None]
        for (a, va), (b, vb) in zip(given, given[1:], strict=False):
            if va > vb:
                raise ValueError(f"{a} ({va}) must not be above {b} ({vb}): expected "
                                 "det_thresh <= high_thresh <= new_track_thresh")

    def resolve(self, defaults: dict[str, float]) -> StreamOptions:
        """Every unset threshold from ``defaults`` (:func:`model_tracker_defaults`), moved to fit the set ones:
        ``det_thresh`` no higher than a set ``high_thresh``/``new_track_thresh``, ``high_thresh`` between
        ``det_thresh`` and a set ``new_track_thresh``, ``new_track_thresh`` no lower than ``high_thresh``;
        ``prior_thresh`` from ``defaults["prior_thresh"]`` (0 where it has none)."""
        det, high, new = self.det_thresh, self.high_thresh, self.new_track_thresh
        if det is None:
            det = min([defaults["det_thresh"]] + [v for v in (high, new) if v is not None])
        if high is None:
            high = min(max(defaults["high_thresh"], det), new if new is not None else 1.0)
        if new is None:
            new = max(defaults["new_track_thresh"], high)
        parts: dict[str, Any] = {k: defaults[k] if getattr(self, k) is None else getattr(self, k)
                                 for k in ("part_height_ratio", "part_containment", "part_similarity")}
        prior = defaults.get(PRIOR_KEY, 0.0) if self.prior_thresh is None else self.prior_thresh
        return replace(self, det_thresh=det, high_thresh=high, new_track_thresh=new, prior_thresh=prior, **parts)

    def tracker_config(self) -> TrackerConfig:
        unset = [k for k in TRACKER_KEYS if getattr(self, k) is None]
        if unset:
            raise ValueError(f"{', '.join(unset)} must be resolved (Engine.new_stream does it) before building a "
                             "tracker")
        buffer = 30 if self.max_lost_seconds is None else int(round(self.max_lost_seconds * 30))
        return TrackerConfig(
            embedding_thresh=self.embedding_thresh,
            iou_thresh=self.iou_thresh,
            track_buffer=buffer,
            **{k: getattr(self, k) for k in TRACKER_KEYS},
        )


@dataclass(frozen=True)
class TrackResult:
    """One output track: ``box`` is x1, y1, x2, y2 in original image pixels."""

    track_id: int
    box: tuple[float, float, float, float]
    score: float
    state: str


@dataclass
class FrameResult:
    """The result of one frame of one stream (frames numbered from 1)."""

    frame_index: int
    tracks: list[TrackResult]
    timings_ms: dict[str, float] = field(default_factory=dict)
    counts: list[CounterTotals] = field(default_factory=list)  # each counter's totals after this frame
    crossings: list[Crossing] = field(default_factory=list)  # the tracks counted in this frame


class StreamState:
    """Everything one stream carries from frame t-1 to frame t.

    Attributes:
        options: the stream's settings.
        tracker: ids, Kalman states, embeddings and lifecycle of the stream's tracks.
        node_ids: ``[T]`` int64 ids of the tracks used as graph nodes in the next frame.
        node_boxes: ``[T, 4]`` float32 x1, y1, x2, y2 original pixels of those tracks in the last frame.
        node_features: ``[T, C]`` float32 RoIAlign crops of the last frame's backbone map at those boxes, a tensor
            on the engine's device (kept there between frames: no copy back to the host per frame).
        sizer: the input-size choice of an ``"auto"`` stream, else None.
        counters: the stream's counters (``options.counters``), their totals and what they know of its tracks.
        model: the fingerprint (``Engine.model_fingerprint``) of the network whose embeddings and tracklet
            features the tracks carry; None: not recorded (a snapshot from before it was).
        camera: the camera-motion estimate (``options.camera_motion``), else None.
        scene: with ``camera`` and counters, the reference frame that keeps the counters' lines and zones where
            they were drawn in the scene (:mod:`gsdt_core.scene_anchor`), else None.
    """

    def __init__(self, options: StreamOptions, tracker: Tracker, channels: int,
                 sizer: InputSizer | None = None, model: str | None = None) -> None:
        self.options = options
        self.tracker = tracker
        self.model = model
        self.sizer = sizer
        self.counters = StreamCounters(options.counters, options.fps)
        self.node_ids = np.zeros((0,), dtype=np.int64)
        self.node_boxes = np.zeros((0, 4), dtype=np.float32)
        self.node_features = torch.zeros((0, channels), dtype=torch.float32)
        self.camera = CameraMotion() if options.camera_motion else None
        self.scene: SceneAnchor | None = None

    @property
    def frame_index(self) -> int:
        """Frames processed so far (0 before the first)."""
        return self.tracker.frame_id

    @property
    def num_live_tracks(self) -> int:
        return self.tracker.num_tracks

    def made_by_other(self, fingerprint: str | None) -> bool:
        """Whether this stream's tracks belong to other weights than those of ``fingerprint``
        (``Engine.model_fingerprint``); a stream or a side that does not say (None) is taken as the same."""
        return self.model is not None and fingerprint is not None and self.model != fingerprint

    @property
    def input_size(self) -> tuple[int, int] | None:
        """The network input ``(width, height)`` this stream's next frame is letterboxed to; None: the
        engine's. (Read by the service's decode threads, to resize a frame before its step.)"""
        if self.sizer is not None:
            return self.sizer.size
        return self.options.input_size if isinstance(self.options.input_size, tuple) else None

    def forget_tracks(self) -> None:
        """Drop every track and the graph's tracklet nodes (e.g. when the frames change size: their boxes and
        motion are in the old frames' pixels); the frame count and the id counter go on."""
        self.tracker.clear()
        self.node_ids = np.zeros((0,), dtype=np.int64)
        self.node_boxes = np.zeros((0, 4), dtype=np.float32)
        self.node_features = self.node_features[:0]
        self.counters.forget_tracks()
        self.counters.unfollow_camera()  # the lines and zones are pixels of the frames as they come again
        if self.sizer is not None:
            self.sizer.reset()  # another camera, perhaps: its people decide again
        if self.camera is not None:
            self.camera.reset()
        self.scene = None

    def follow_camera(self, image: np.ndarray | PreparedFrame) -> None:
        """Move the tracks and the next graph's tracklet boxes with the camera's motion from the previous frame
        to ``image`` (this stream's next frame, BGR or as ``Engine.prepare`` made it), where ``camera_motion``
        is on and the motion can be told; the counters' lines and zones keep their place in the scene."""
        if self.camera is None:
            return
        # the frame itself where there is one, so that the estimate does not depend on the size it was prepared at
        frame = image.original if isinstance(image, PreparedFrame) else image
        # no corners on the people tracked in the previous frame: their own motion is not the camera's
        people = self.node_boxes
        if frame is not None:
            width = frame.shape[1]
            affine = self.camera.update(frame, (width, frame.shape[0]), exclude=people)
        else:  # only the resized copy (of all of the frame)
            lb = cast(PreparedFrame, image).letterbox
            width = lb.orig_width
            affine = self.camera.update(cast(PreparedFrame, image).rgb, (lb.orig_width, lb.orig_height), rgb=True,
                                        exclude=people)
        if affine is not None:
            self.tracker.apply_camera_motion(affine)
            if len(self.node_boxes):
                self.node_boxes = warp_boxes(self.node_boxes, affine)  # float32 in, float32 out
        self._follow_scene(self.camera.grey, width, affine)

    def _follow_scene(self, grey: np.ndarray | None, frame_width: int, affine: np.ndarray | None) -> None:
        """The counters' lines and zones keep their place in the scene: ``grey`` (this frame's grey copy, of the
        ``frame_width`` wide original) registered against a reference frame, so that they do not drift as the
        frame-to-frame ``affine`` would carry them; no counters, no reference."""
        if not len(self.counters) or grey is None:
            self.scene = None
            return
        if self.scene is None:
            self.scene = SceneAnchor()
        motion = self.scene.update(grey, frame_width, affine, self.node_boxes)  # node_boxes: moved to this frame
        if motion is not None:
            self.counters.follow_camera(motion)

    def to_bytes(self) -> bytes:
        def arr(a: np.ndarray) -> dict:
            return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}

        return msgpack.packb({
            "format": STATE_FORMAT,
            "options": {**asdict(self.options), "counters": [c.to_dict() for c in self.options.counters]},
            "tracker": self.tracker.to_bytes(),
            "node_ids": arr(self.node_ids),
            "node_boxes": arr(self.node_boxes),
            "node_features": arr(self.node_features.detach().float().cpu().numpy()),
            "sizer": self.sizer.to_dict() if self.sizer is not None else None,
            "model": self.model,
            "counters": self.counters.to_dict() if len(self.counters) else None,
            "camera": self.camera.to_dict() if self.camera is not None else None,
            "scene": self.scene.to_dict() if self.scene is not None else None,
        }, use_bin_type=True)

    @classmethod
    def from_bytes(cls, data: bytes) -> "StreamState":
        """Restore a state written by :meth:`to_bytes` (a session store's snapshot); ``ValueError`` saying what
        does not fit when the bytes are damaged or were written by a version with other fields."""
        try:
            blob = msgpack.unpackb(data, raw=False)
        except (ValueError, msgpack.UnpackException) as exc:  # ExtraData, FormatError, StackError, truncated
            raise ValueError(f"not a serialised stream state: not one msgpack map ({type(exc).__name__})") from exc
        if not isinstance(blob, dict) or blob.get("format") != STATE_FORMAT:
            raise ValueError(f"not a serialised stream state (expected format {STATE_FORMAT!r})")
        try:
            return cls._from_blob(blob)
        except KeyError as exc:
            raise ValueError(f"stream state (format {STATE_FORMAT!r}): no {exc} in it") from exc
        except (TypeError, AttributeError, IndexError) as exc:  # a field of another shape or version
            raise ValueError(f"stream state (format {STATE_FORMAT!r}): {type(exc).__name__}: {exc}") from exc

    @classmethod
    def _from_blob(cls, blob: dict) -> "StreamState":
        def arr(d: dict) -> np.ndarray:
            return np.frombuffer(d["data"], dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()

        features = arr(blob["node_features"])
        tracker = Tracker.from_bytes(blob["tracker"])
        options = StreamOptions(**blob["options"])
        # a snapshot from before the two bands lacks the newer thresholds: they are the ones its tracker runs with
        options = replace(options, **{k: getattr(tracker.config, k) for k in TRACKER_KEYS
                                      if getattr(options, k) is None})
        sizer = InputSizer.from_dict(blob["sizer"]) if blob.get("sizer") else None
        model = blob.get("model")
        if model is not None and not isinstance(model, str):
            raise ValueError(f"stream state: expected the model fingerprint as a string, got {model!r}")
        state = cls(options, tracker, features.shape[1], sizer, model)
        state.node_ids = arr(blob["node_ids"])
        state.node_boxes = arr(blob["node_boxes"])
        state.node_features = torch.from_numpy(features.astype(np.float32, copy=False))
        state.counters = StreamCounters.from_dict(options.counters, blob.get("counters"), options.fps)
        if state.camera is not None and blob.get("camera"):
            state.camera = CameraMotion.from_dict(blob["camera"])
        if state.camera is not None and blob.get("scene"):
            state.scene = SceneAnchor.from_dict(blob["scene"])
        return state


def _auto_int8(model: GSDT, device: torch.device, calibration: Calibration | str | Path,
               fused: bool) -> tuple[str, Calibration | str | Path | None]:
    """What ``auto`` runs when the weights have an int8 calibration: ``("int8", calibration)`` on a CPU with
    oneDNN's quantized engine, for the light (MobileNetV2) backbone on the fused path; else ``("auto", None)``,
    the float path. An artefact that does not fit the weights (unreadable, made for other weights) is passed
    over with a warning rather than refused, as ``int8`` refuses it: ``auto`` promises the fastest mode that
    works, and the float path still does.

    Why int8 comes first: on the bundled model it keeps HOTA within 1 point of fp32 on every validation view and
    its step is the fastest on both CPUs measured (AMX: 29.0 frames/s against 24.8 for bf16-mixed; AVX2 without
    bf16: 19.5 against 15.3 for the fused fp32 step, in one run; README, "Performance").
    """
    from gsdt_core.models.backbones.mobilenet import MobileNetV2Backbone
    from gsdt_core.quantization import CalibrationError, int8_supported

    if device.type != "cpu" or not fused or not int8_supported() \
            or not isinstance(model.backbone, MobileNetV2Backbone):
        return "auto", None
    if isinstance(calibration, Calibration):
        return "int8", calibration
    try:
        return "int8", load_calibration(Path(calibration), model.backbone)
    except CalibrationError as exc:
        warnings.warn(f"precision auto: int8 passed over ({exc}); running the float path", stacklevel=3)
        return "auto", None


class Engine:
    """A loaded network shared by every stream, and the batched per-frame step.

    Args:
        model: the network (moved to ``device`` and put in eval mode here).
        device: ``"cpu"`` or ``"cuda"``.
        precision: ``"fp32"``, ``"bf16"``, ``"fp16"``, ``"int8"`` or ``"auto"``: int8 on a CPU where a
            ``calibration`` fitting the light weights is given (:func:`_auto_int8`), else bf16 where the hardware
            runs it fast, else fp32.
        weights_description: what was loaded, for logs and ``/readyz``.
        calibration: int8 (needed there) and auto: the backbone's calibration (``gsdt_core.quantization``), or
            the path of its artefact; checked against the weights here.
        auto_input_size: what a stream that sets no ``input_size`` gets: ``"auto"`` (True; the service and
            ``gsdt track`` when no input size is configured) or the engine's size (False).

    Raises:
        CalibrationError: int8 without a calibration, or with one that is unreadable or made for other weights.
    """

    def __init__(self, model: GSDT, device: str = "cpu", precision: str = "fp32",
                 weights_description: str = "random initialisation", optimize: bool = True,
                 compile: bool = False, mixed: bool = False,
                 calibration: Calibration | str | Path | None = None, auto_input_size: bool = False) -> None:
        self.device = torch.device(device)
        self.auto_input_size = auto_input_size
        self.model = model.to(self.device).eval()
        if precision.strip().lower() == "auto" and calibration is not None:
            precision, calibration = _auto_int8(self.model, self.device, calibration, optimize and not compile)
        self.precision: Precision = resolve_precision(precision, self.device)
        self.weights_description = weights_description
        self.calibration: Calibration | None = None
        if self.precision.name == "int8":
            from gsdt_core.models.backbones.mobilenet import MobileNetV2Backbone
            from gsdt_core.quantization import CalibrationError

            if not optimize or compile:
                raise ValueError("int8 runs the fused fast path only (optimize=True, compile=False)")
            if not isinstance(self.model.backbone, MobileNetV2Backbone):
                raise ValueError(f"int8 supports the MobileNetV2 backbone of the light configurations; this "
                                 f"model's is {type(self.model.backbone).__name__} (config '{self.config.name}')")
            if calibration is None:
                raise CalibrationError("int8 needs the weights' calibration artefact (made by `gsdt quantize`); "
                                       "none was given")
            self.calibration = calibration if isinstance(calibration, Calibration) \
                else load_calibration(Path(calibration), self.model.backbone)
        # optimize: run a fused inference copy of the backbone and heads (gsdt_core.fastpath), built on the first
        # step or in warmup(); False runs ``model`` itself (the eager reference the benchmark compares with).
        self.optimize = optimize
        # compile: also torch.compile the fused backbone (warm up every batch size first: see warmup()).
        self.compile = compile and optimize
        # mixed: under bf16/fp16 only the encoder runs reduced: MobileNetV2's FPN neck (see fastpath), the graph,
        # the GNN layers and the heads run in fp32 (step_batch).
        self.mixed = mixed
        # stage_sync: on CUDA, synchronise after the backbone and the GNN so that the per-stage timings are true
        # (benchmarks); off, a step waits for the device only where results come back to the host (the decoded
        # detections, then the tracklet crops), and the GPU stages' time shows up under "decode".
        self.stage_sync = False
        self._net: GSDT | None = None
        self._fingerprint: str | None = None
        self._host_buffers: dict[tuple[int, int, int], np.ndarray] = {}

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def precision_mode(self) -> str:
        """What the network runs in: ``"fp32"``, ``"bf16"``, ``"bf16-mixed"``, ... (see ``PRECISION_MODES``)."""
        name = self.precision.name
        return f"{name}-mixed" if self.mixed and name not in ("fp32", "int8") else name

    @classmethod
    def from_config(cls, config: ModelConfig, device: str = "cpu", precision: str = "fp32",
                    seed: int = 0, optimize: bool = True, compile: bool = False,
                    mixed: bool = False) -> "Engine":
        """A randomly initialised network (reproducible with ``seed``): for tests and benchmarks."""
        torch.manual_seed(seed)
        return cls(build_model(config), device, precision, f"random initialisation of '{config.name}' (seed {seed})",
                   optimize=optimize, compile=compile, mixed=mixed)

    @classmethod
    def load(cls, weights: str | Path | None = None, device: str = "cpu",
             input_size: tuple[int, int] | None = None, precision: str = "fp32",
             optimize: bool = True, compile: bool = False, mixed: bool = False,
             calibration: str | Path | None = None, auto_input_size: bool = False) -> "Engine":
        """Load a checkpoint (ours or a released GSDT one); ``None`` loads the bundled default model.

        ``calibration``: int8's artefact; None: ``W.int8.pt`` beside the weights ``W.pt`` (where
        ``gsdt quantize`` writes by default; the bundled model has its own). ``auto`` runs int8 where that
        artefact exists and fits (see ``Engine``), else the float path.
        """
        path = Path(weights) if weights is not None else default_weights_path()
        model, report = load_checkpoint(path, map_location="cpu")
        if input_size is not None:
            model.config = model.config.replace(input_width=input_size[0], input_height=input_size[1])
        desc = f"{path} ({report.source_format}, config '{report.config.name}')"
        return cls(model, device, precision, desc, optimize=optimize, compile=compile, mixed=mixed,
                   calibration=calibration_for(precision, path, calibration), auto_input_size=auto_input_size)

    def network(self) -> GSDT:
        """The module the step runs: the fused inference copy (built once) or, unoptimised, ``model``."""
        if not self.optimize:
            return self.model
        if self._net is None:
            if self.calibration is not None:  # int8: the fp32 fast path with the int8 backbone
                net = build_inference_net(self.model, resolve_precision("fp32", self.device))
                backbone, qparams = self.model.backbone, self.calibration.state
                # one copy per input shape: PyTorch's int8 convolutions are fast only at their first call's shape
                net.backbone = Int8BackboneByShape(lambda: int8_backbone(backbone, qparams))
                self._net = net
            else:
                self._net = build_inference_net(self.model, self.precision, compile=self.compile,
                                                mixed=self.mixed)
        return self._net

    def refresh(self) -> None:
        """Rebuild the fused inference copy on the next step (after the model's weights were changed)."""
        self._net = None
        self._fingerprint = None

    @property
    def model_fingerprint(self) -> str:
        """The SHA-256 of the model's weights (:func:`gsdt_core.models.fingerprint.state_fingerprint`): the
        embeddings and tracklet features of this engine's streams belong to it. The same weights at another
        precision or on another device have the same fingerprint. Computed on first use (a few ms for the light
        model), again after :meth:`refresh`."""
        if self._fingerprint is None:
            self._fingerprint = state_fingerprint(self.model)
        return self._fingerprint

    def warmup(self, batch_sizes: Sequence[int] = (1,), frames: int = 2) -> float:
        """Build the inference copy and run ``frames`` steps per batch size on grey frames, on throwaway streams,
        so that first requests do not pay for it (oneDNN primitive creation). With ``auto_input_size`` also each
        batch size at each smaller size a stream may move to (``size_rungs``; int8 builds its copy for each shape,
        ``Int8BackboneByShape``). Returns the seconds it took."""
        start = time.perf_counter()
        cfg = self.config
        grey = np.full((cfg.input_height, cfg.input_width, 3), 127, dtype=np.uint8)
        for b in batch_sizes:
            states = [self.new_stream() for _ in range(int(b))]
            for _ in range(frames):
                self.step_batch(states, [grey] * len(states))
        if self.auto_input_size:
            for size in size_rungs(cfg.input_size)[1:]:
                for b in batch_sizes:
                    states = [self.new_stream(StreamOptions(input_size=size)) for _ in range(int(b))]
                    for _ in range(frames):
                        self.step_batch(states, [grey] * len(states))
        return time.perf_counter() - start

    @property
    def default_det_thresh(self) -> float:
        """The model's (low) detection threshold: chosen on validation frames for trained models, else the
        paper's 0.4."""
        return self.tracker_defaults["det_thresh"]

    @property
    def tracker_defaults(self) -> dict[str, float]:
        """The model's tracker thresholds (:func:`model_tracker_defaults` of its extras)."""
        return model_tracker_defaults(self.config.extras)

    @property
    def prior_default(self) -> float:
        """The streams' default ``prior_thresh`` (:func:`model_prior_thresh` of the model's extras; 0: off)."""
        return model_prior_thresh(self.config.extras)

    @property
    def stream_defaults(self) -> dict[str, float]:
        """What a stream gets for the thresholds it does not set: :attr:`tracker_defaults` and ``prior_thresh``."""
        return {**self.tracker_defaults, PRIOR_KEY: self.prior_default}

    @property
    def max_person_height(self) -> float:
        """The tallest median person height (network-input pixels) the model was trained on: its checkpoint's
        ``extras.person_height`` upper bound, else the training recipe's default."""
        recorded = self.config.extras.get("person_height")
        return float(recorded[1]) if recorded else DEFAULT_MAX_PERSON_HEIGHT

    def _resolved(self, options: StreamOptions | None) -> StreamOptions:
        """``options`` as a stream of this engine runs them: thresholds resolved, the engine's input size policy."""
        options = (options or StreamOptions()).resolve(self.stream_defaults)
        if options.prior_thresh and self.model.person_prior is None:
            raise ValueError(f"prior_thresh {options.prior_thresh}: this model has no person prior (add one with "
                             "`gsdt prior`), expected 0 or none")
        if options.input_size is None and self.auto_input_size:
            options = replace(options, input_size=AUTO_SIZE)
        if options.layer is not None and not 0 <= options.layer <= self.model.num_layers:
            raise ValueError(f"layer must be in 0..{self.model.num_layers}, got {options.layer}")
        return options

    def reconfigure(self, state: StreamState, options: StreamOptions) -> None:
        """Run ``state``'s stream with ``options`` from its next frame on, as :meth:`new_stream` takes them
        (unset thresholds: the model's): the tracker's thresholds and lost-track time, and the counters (one
        given again unchanged keeps its totals); the tracks, their ids and the frame count go on.

        Raises:
            ValueError: options out of order, or a change of what a stream keeps for its life (``fps``,
                ``layer``, ``input_size``, ``top_k``); ``state`` is then unchanged.
        """
        resolved = self._resolved(options)
        fixed = [k for k in FIXED_OPTIONS if getattr(resolved, k) != getattr(state.options, k)]
        if fixed:
            raise ValueError(f"{', '.join(fixed)} cannot change during a stream (from "
                             f"{', '.join(f'{k}={getattr(state.options, k)!r}' for k in fixed)} to "
                             f"{', '.join(f'{k}={getattr(resolved, k)!r}' for k in fixed)})")
        config = resolved.tracker_config()
        state.counters.reconfigure(resolved.counters)
        state.tracker.reconfigure(config)
        state.options = resolved
        if not resolved.camera_motion:
            state.camera = None
            state.scene = None  # the counters stay where the camera last put them, in the image from then on
        elif state.camera is None:  # from the next frame on: that one only records the image
            state.camera = CameraMotion()

    def new_stream(self, options: StreamOptions | None = None) -> StreamState:
        options = self._resolved(options)
        tracker = Tracker(options.tracker_config(), frame_rate=options.fps)
        sizer = InputSizer(self.config.input_size, self.max_person_height) if options.input_size == AUTO_SIZE \
            else None
        return StreamState(options, tracker, self.model.channels, sizer, self.model_fingerprint)

    def carry_on(self, state: StreamState, options: StreamOptions | None = None) -> StreamState:
        """A stream of this engine continuing ``state``, which another model made (``state.model`` differs: a
        snapshot from a replica running other weights, say): its tracks' embeddings and tracklet features are in
        that model's feature space, so they end here; the frame count and the id counter go on, so the tracks
        that follow get ids no earlier track had. ``options``: the stream's settings as first given (None: the
        state's, whose unset thresholds were filled in with the other model's defaults)."""
        if options is None:  # the other model's defaults filled in its prior threshold: this one's instead
            options = replace(state.options, prior_thresh=None)
        fresh = self.new_stream(options)
        fresh.tracker.continue_numbering(state.tracker)
        if fresh.options.counters == state.options.counters:  # the counts so far go on, without the old tracks
            fresh.counters = state.counters
            fresh.counters.forget_tracks()
        return fresh

    def step(self, state: StreamState, image: np.ndarray | PreparedFrame) -> FrameResult:
        return self.step_batch([state], [image])[0]

    def prepare(self, image: np.ndarray, input_size: tuple[int, int] | None = None) -> PreparedFrame:
        """The part of a frame's letterbox that can run before its batch (resize, RGB): on the thread that
        decoded it, say, so that the step itself only pads and scales it into the batch buffer. ``input_size``:
        the stream's (``StreamOptions.input_size``); None: the engine's.

        Raises:
            ValueError: not a BGR uint8 ``[H, W, 3]`` image.
        """
        width, height = input_size or self.config.input_size
        return prepare_frame(image, width, height)

    def input_size_of(self, state: StreamState) -> tuple[int, int]:
        """The network input ``(width, height)`` of a stream's next frame: its own, else the engine's."""
        return state.input_size or self.config.input_size

    def _layer_of(self, state: StreamState) -> int:
        return self.model.num_layers if state.options.layer is None else state.options.layer

    @torch.inference_mode()
    def step_batch(self, states: Sequence[StreamState],
                   images: Sequence[np.ndarray | PreparedFrame]) -> list[FrameResult]:
        """One frame for each stream, with one batched network forward; each state advances by one frame.

        Args:
            states: distinct streams (never the same stream twice in one batch).
            images: one BGR uint8 ``[H, W, 3]`` frame per stream, of any size, or the frame already resized
                by ``prepare``.
        """
        if len(states) != len(images):
            raise ValueError(f"got {len(states)} streams and {len(images)} images")
        if len({id(s) for s in states}) != len(states):
            raise ValueError("a batch must not hold two frames of the same stream")
        if not states:
            return []
        for state in states:
            if state.made_by_other(self.model_fingerprint):
                raise ValueError(f"a stream of model {str(state.model)[:12]}... cannot run on model "
                                 f"{self.model_fingerprint[:12]}...: its tracks' embeddings are the other "
                                 "model's; Engine.carry_on(state) continues it with new tracks")
        sizes = [self.input_size_of(s) for s in states]
        if len(set(sizes)) > 1:  # one forward per input size, the results back in the streams' order
            merged: dict[int, FrameResult] = {}
            for size in dict.fromkeys(sizes):
                group = [i for i, s in enumerate(sizes) if s == size]
                merged.update(zip(group, self.step_batch([states[i] for i in group], [images[i] for i in group]),
                                  strict=True))
            return [merged[i] for i in range(len(states))]
        motion_ms = self._follow_cameras(states, images)
        per_layer, boxes_lb, features, timings = self._detect(states, images, sizes[0])
        if motion_ms is not None:
            timings["camera_motion"] = motion_ms
            timings["total"] += motion_ms
        self._probe_sizes(states, images, timings)

        t4 = time.perf_counter()
        results: list[FrameResult] = []
        for b, (state, lb) in enumerate(zip(states, boxes_lb, strict=True)):
            scores, boxes, embs = per_layer[self._layer_of(state)]
            k = state.options.top_k
            sc, bx, em = scores[b, :k], boxes[b, :k], embs[b, :k]
            keep = sc > state.options.det_thresh
            outputs = state.tracker.update(lb.to_original(bx[keep]), sc[keep], em[keep])
            if state.sizer is not None and not state.sizer.decided:
                tracked = [o.box for o in outputs if o.state is TrackState.TRACKED]
                heights = np.array([b[3] - b[1] for b in tracked], dtype=np.float64)
                state.sizer.observe(heights, lb.orig_width, lb.orig_height)
            tracks = [TrackResult(o.track_id, _clip_box(o.box, lb.orig_width, lb.orig_height), float(o.score),
                                  _state_name(o.state)) for o in outputs]
            result = FrameResult(frame_index=state.tracker.frame_id, tracks=tracks)
            if len(state.counters):  # on the boxes as reported, so that a client can check them
                result.crossings = state.counters.update(
                    [(t.track_id, t.box) for t in tracks if t.state == TrackState.TRACKED.value],
                    state.tracker.track_ids)
                result.counts = state.counters.totals()
            results.append(result)
        t5 = time.perf_counter()
        self._cache_nodes(states, boxes_lb, features)
        t6 = time.perf_counter()
        timings["association"] = (t5 - t4) * 1e3
        timings["node_cache"] = (t6 - t5) * 1e3
        timings["total"] += (t6 - t4) * 1e3
        timings["batch_size"] = float(len(states))
        for r in results:
            r.timings_ms = dict(timings)
        return results

    @staticmethod
    def _follow_cameras(states: Sequence[StreamState], images: Sequence[np.ndarray | PreparedFrame]
                        ) -> float | None:
        """Each stream with ``camera_motion`` follows its camera to its frame (``StreamState.follow_camera``),
        before the graph is built on its tracklets' boxes; the ms it took, None when no stream has it on."""
        if all(s.camera is None for s in states):
            return None
        start = time.perf_counter()
        for image in images:  # a frame to refuse is refused before any stream's state is touched
            if not isinstance(image, PreparedFrame):
                check_bgr(image)
        for state, image in zip(states, images, strict=True):
            state.follow_camera(image)
        return (time.perf_counter() - start) * 1e3

    def _probe_sizes(self, states: Sequence[StreamState], images: Sequence[np.ndarray | PreparedFrame],
                     timings: dict[str, float]) -> None:
        """The input sizer's probe (``gsdt_core.input_sizer``): the frames of undecided ``auto`` streams that
        want it run once more at their sizer's ``probe_size``, without tracklets, and the heights of the
        detections there that could start a track (``high_thresh``) go to the sizer; ``timings["size_probe"]``
        (ms, in ``total``) when it ran. A frame prepared without its original is not probed."""
        probing = [i for i, (s, img) in enumerate(zip(states, images, strict=True))
                   if s.sizer is not None and s.sizer.wants_probe
                   and not (isinstance(img, PreparedFrame) and img.original is None)]
        if not probing:
            return
        start = time.perf_counter()
        by_size: dict[tuple[int, int], list[int]] = {}
        for i in probing:
            by_size.setdefault(cast(InputSizer, states[i].sizer).probe_size, []).append(i)
        for size, group in by_size.items():
            per_layer, lbs, _, _ = self._detect([states[i] for i in group], [images[i] for i in group], size,
                                                tracklets=False)
            for b, (i, lb) in enumerate(zip(group, lbs, strict=True)):
                state, sizer = states[i], cast(InputSizer, states[i].sizer)
                scores, boxes, _ = per_layer[self._layer_of(state)]
                sc, bx = scores[b, :state.options.top_k], boxes[b, :state.options.top_k]
                found = lb.to_original(bx[sc >= state.tracker.config.high_thresh])
                sizer.observe_probe(found[:, 3] - found[:, 1], lb.orig_width, lb.orig_height)
        timings["size_probe"] = (time.perf_counter() - start) * 1e3
        timings["total"] += timings["size_probe"]

    def _detect(self, states: Sequence[StreamState], images: Sequence[np.ndarray | PreparedFrame],
                size: tuple[int, int] | None = None, tracklets: bool = True
                ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]], list[Letterbox], torch.Tensor,
                           dict[str, float]]:
        """The network part of a step: letterbox, backbone, graph + GNN with the states' cached tracklets
        (``tracklets`` False: none, as on a stream's first frame), heads and peaks of every layer the states
        read; every frame is letterboxed to ``size`` (width, height; None: the engine's). A state with a
        ``prior_thresh`` gets the score 0 for each peak whose person prior (``box_prior``) is below it.

        Returns:
            layer -> (scores ``[B, K]``, boxes ``[B, K, 4]`` network-input pixels, embeddings ``[B, K, D]``) on
            the host; the letterboxes; frame t's backbone map ``[B, C, h, w]``; stage timings (ms).
        """
        t0 = time.perf_counter()
        size = size or self.config.input_size
        width, height = size
        net = self.network()
        if self.optimize:
            batch, boxes_lb = self._letterbox_batch(images, size)
        else:
            inputs, boxes_lb = [], []
            for img in images:
                if isinstance(img, PreparedFrame):
                    hwc = np.empty((height, width, 3), dtype=np.float32)
                    lb = letterbox_into(img, hwc)
                    chw = np.ascontiguousarray(hwc.transpose(2, 0, 1))
                else:
                    chw, lb = letterbox_image(img, width, height)
                inputs.append(chw)
                boxes_lb.append(lb)
            batch = torch.from_numpy(np.stack(inputs)).to(self.device, non_blocking=True)
            if self.precision.channels_last:
                batch = batch.contiguous(memory_format=torch.channels_last)
        t1 = time.perf_counter()

        graph_nodes = self._tracklets(states, boxes_lb) if tracklets \
            else TrackletBatch.empty(self.model.channels, self.device)
        layers = sorted({self._layer_of(s) for s in states})
        prior_thresholds = [s.options.prior_thresh or 0.0 for s in states]
        prior = net.person_prior if any(prior_thresholds) else None
        with autocast_context(self.precision, self.device):
            if prior is not None:
                features, tap16, tap32 = cast(TappedBackbone, net.backbone).forward_with_taps(batch)
            else:
                features = net.backbone(batch)  # [B, C, h, w]
            t2 = self._sync_time()
        # mixed: the graph, the GNN layers and the heads run in fp32 on the encoder's output (a few % of the
        # FLOPs; under bf16 they moved near-threshold scores enough to change tracks)
        mixed = self.mixed and self.precision.dtype is not None
        with autocast_context(self.precision, self.device) if not mixed else contextlib.nullcontext():
            maps = layer_features(net, features, graph_nodes, layers,
                                  dtype=torch.float32 if mixed else None)  # layer -> [B, C, h, w] (or factored)
            t3 = self._sync_time()
            k = max(s.options.top_k for s in states)
            decoded = {layer: detect(net.heads[layer], maps[layer], k, self.config.down_ratio) for layer in layers}
            t4 = self._sync_time()
        per_layer = {layer: _to_host(d) for layer, d in decoded.items()}
        t5 = time.perf_counter()
        if prior is not None:  # a detection the prior does not support scores 0: below every det_thresh
            p16, p32 = prior(tap16, tap32)  # [B, H/16, W/16], [B, H/32, W/32] fp32
            for layer, d in decoded.items():
                support = box_prior(p16, p32, d.boxes).cpu().numpy()  # [B, K]
                scores = per_layer[layer][0]
                for b, thresh in enumerate(prior_thresholds):
                    if thresh:
                        scores[b][support[b] < thresh] = 0.0
        t6 = time.perf_counter()
        timings = {
            "letterbox": (t1 - t0) * 1e3,
            "backbone": (t2 - t1) * 1e3,
            "gnn_heads": (t4 - t2) * 1e3,
            "graph_gnn": (t3 - t2) * 1e3,
            "heads": (t4 - t3) * 1e3,  # heads and peak finding (on a GPU without stage_sync: up to the copy)
            "decode": (t5 - t4) * 1e3,  # the detections' copy to the host
            "total": (t6 - t0) * 1e3,
        }
        if prior is not None:
            timings["person_prior"] = (t6 - t5) * 1e3
        return per_layer, boxes_lb, features, timings

    def _letterbox_batch(self, images: Sequence[np.ndarray | PreparedFrame], size: tuple[int, int] | None = None
                         ) -> tuple[torch.Tensor, list[Letterbox]]:
        """Letterbox every frame straight into one ``[B, H, W, 3]`` float32 host buffer (pinned on CUDA, reused
        across steps of the same batch size and input ``size`` (width, height)) and hand it over as the
        channels-last ``[B, 3, H, W]`` input. ``size``: None is the engine's. An int8 backbone with an
        ``input_quantizer`` gets its quint8 input instead, looked up from the frames' bytes (``QuantizedInput``:
        the values its own quantization makes of the float input, to the bit)."""
        size = size or self.config.input_size
        key = (len(images), size[1], size[0])
        quantizer = getattr(self.network().backbone, "input_quantizer", None)
        if quantizer is not None and self.device.type == "cpu":  # int8: the quint8 input straight from the bytes
            raw = np.empty((*key, 3), dtype=np.uint8)
            boxes_lb = [quantizer.letterbox_into(img, raw[b]) for b, img in enumerate(images)]
            return quantizer.tensor(raw), boxes_lb
        if self.device.type == "cuda":
            host = self._host_buffers.get(key)
            if host is None:
                host = torch.empty((*key, 3), dtype=torch.float32).pin_memory().numpy()
                self._host_buffers[key] = host
        else:
            host = np.empty((*key, 3), dtype=np.float32)  # the batch tensor shares it: a fresh one per step
        boxes_lb = [letterbox_into(img, host[b]) for b, img in enumerate(images)]
        batch = torch.from_numpy(host).permute(0, 3, 1, 2)  # channels-last view [B, 3, H, W]
        if self.device.type != "cpu":
            batch = batch.to(self.device, non_blocking=True)
        return batch, boxes_lb

    def _sync_time(self) -> float:
        if self.stage_sync and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _tracklets(self, states: Sequence[StreamState], lbs: Sequence[Letterbox]) -> TrackletBatch:
        feats, boxes, index = [], [], []
        for b, (s, lb) in enumerate(zip(states, lbs, strict=True)):
            if len(s.node_ids) == 0:
                continue
            feats.append(to_device(s.node_features, self.device))  # there already, unless just restored
            boxes.append(lb.to_input(s.node_boxes).astype(np.float32))
            index.append(np.full(len(s.node_ids), b, dtype=np.int64))
        if not feats:
            return TrackletBatch.empty(self.model.channels, self.device)
        # Boxes and image indices stay on the host, where the graph is built (GSDT.host_graph).
        return TrackletBatch(
            features=torch.cat(feats),
            boxes=torch.from_numpy(np.concatenate(boxes)),
            batch_index=torch.from_numpy(np.concatenate(index)),
        )

    def _cache_nodes(self, states: Sequence[StreamState], lbs: Sequence[Letterbox],
                     features: torch.Tensor) -> None:
        """Crop frame t's backbone map at the boxes of the tracks matched in frame t, for frame t+1."""
        ids, boxes, index = [], [], []
        for b, s in enumerate(states):
            node_ids, node_boxes = s.tracker.node_tracks()
            ids.append(node_ids)
            boxes.append(node_boxes.astype(np.float32))
            index.append(np.full(len(node_ids), b, dtype=np.int64))
        all_boxes = (np.concatenate([lb.to_input(bx) for bx, lb in zip(boxes, lbs, strict=True)]) if boxes
                     else np.zeros((0, 4)))
        # Boxes on the host (roi_align lays out its sampling grid there); the crops stay on the device for the
        # next frame's graph.
        crops = self.model.crop_tracklets(
            features,  # bf16 stays bf16: roi_align widens the rows it reads
            torch.from_numpy(all_boxes.astype(np.float32)),
            torch.from_numpy(np.concatenate(index)),
        ).float()  # [T, C]
        start = 0
        for s, node_ids, node_boxes in zip(states, ids, boxes, strict=True):
            n = len(node_ids)
            s.node_ids = node_ids.astype(np.int64)
            s.node_boxes = node_boxes
            s.node_features = crops[start:start + n]
            start += n


def _to_host(d: DecodedDetections) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scores ``[B, K]``, boxes ``[B, K, 4]``, embeddings ``[B, K, D]`` as numpy float32, in one device-to-host
    copy (one wait for the device instead of three)."""
    if d.scores.device.type == "cpu":
        return d.scores.numpy(), d.boxes.numpy(), d.embeddings.numpy()
    packed = torch.cat([d.scores[..., None], d.boxes, d.embeddings], dim=-1).cpu().numpy()  # [B, K, 5 + D]
    return packed[..., 0], packed[..., 1:5], packed[..., 5:]


def _clip_box(box: tuple[float, ...], width: int, height: int) -> tuple[float, float, float, float]:
    """A track's Kalman box may reach past the frame; results stay inside it."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return (min(max(x1, 0.0), width), min(max(y1, 0.0), height), min(max(x2, 0.0), width), min(max(y2, 0.0), height))


def _state_name(state: TrackState) -> str:
    return state.name.lower()
