"""`onnx-hands`: MediaPipe Hands' own models on onnxruntime, the default learned detector.

The palm detector and hand-landmark model (lite or full) are MediaPipe's, converted to ONNX by
`edge-agent models provision`; the pipeline around them is MediaPipe's too, re-implemented in
`onnx_hands_geometry.py`: letterboxed palm detection with SSD anchors and weighted NMS,
palm → rotated hand ROI, a 224 px affine crop, landmark projection back to the image,
handedness, metric world landmarks, and tracking, where the last frame's landmarks give the next
ROI and the palm detector runs only when a hand is lost or its presence score drops.

Why not mediapipe itself: it pulls in its own graph runtime, executor threads and OpenCV build
(and its last release with these models pins old dependencies); here each model is one
onnxruntime session whose threads are ours to set. Two intra-op threads by default (one on a
one-core machine): on the 2-core clinic box they cut a tracked frame from about 5 to 3.5 ms.
They do not fight the recorder over the cores because the pool's workers stop spinning the
moment a run returns (`session.force_spinning_stop`): spinning on, the idle pool of one session
held a core through the other's run and through the wait for the next frame (measured with
that entry taken out of `session_options`: palm detection on every frame took 21 ms at 2 threads
instead of 13 at 1, and a recording 14 ms more CPU per frame). The recorder
does its part: the trial video is encoded after detection, and the store's writer runs nicer.
`benchmarks/bench_detectors.py --threads 1,2` and `benchmarks/bench_hands_recorder.py` measure
both settings.

Conventions match `mediapipe-hands` so the two can be swapped: keypoints are named as
`types.HAND_LANDMARKS` (`index_finger_tip` answers to `index_tip` too), pixel centres are
integers (DESIGN §4: `u_px = x * width`, OpenCV's coordinate), a point that MediaPipe
extrapolates beyond the image gets confidence 0, and `hand` names the subject's hand in an
unmirrored camera image (MediaPipe labels as if the image were a mirrored selfie). Other points
carry the hand presence score as their confidence.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import HAND_LANDMARKS, Frame, Keypoints2D, PluginError

from . import hand_common
from . import onnx_hands_geometry as geo
from .hand_common import MODELS

#: hand_landmark_tracking_cpu.pbtxt: AssociationNormRectCalculator min_similarity_threshold
_SAME_HAND_IOU = 0.5

#: Measured better than 1 on the 2-core box; more than 2 cores were not there to measure.
MAX_DEFAULT_THREADS = 2


def default_intra_op_threads() -> int:
    """Two, or fewer where the process may use fewer cores: a second thread without a second
    core only waits for the first."""
    usable = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
              else os.cpu_count() or 1)
    return max(1, min(MAX_DEFAULT_THREADS, usable))


OPTIONS = {
    **hand_common.OPTIONS,
    "intra_op_threads": Option(int, default_intra_op_threads(),
                               "onnxruntime intra-op threads per model session (default: 2, "
                               "or 1 on a one-core machine)", at_least=1),
}


def session_options(intra_op_threads: int):
    """How onnx-hands runs a model: one sequential graph, `intra_op_threads` threads whose
    workers stop spinning as soon as a run returns (see the module's docstring)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = intra_op_threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.force_spinning_stop", "1")
    return so


def _model_files(model: str) -> tuple[str, str]:
    return f"palm_detection_{model}.onnx", f"hand_landmark_{model}.onnx"


def unavailable_reason() -> str | None:
    """Why the detector cannot run here, found without loading any model."""
    if importlib.util.find_spec("onnxruntime") is None:
        return "needs onnxruntime: pip install onnxruntime"
    from edge_agent import models

    missing = models.missing([f for m in MODELS for f in _model_files(m)])
    if missing:
        return (f"run edge-agent models provision (missing in {models.data_dir()}: "
                f"{', '.join(missing)})")
    if models.out_of_date():
        return (f"run edge-agent models provision (the models in {models.data_dir()} were "
                f"converted by another edge-agent version)")
    return None


@hookimpl
def register_detectors(register):
    register("onnx-hands", OnnxHands, options=OPTIONS,
             summary="MediaPipe Hands models on onnxruntime, with MediaPipe's tracking",
             unavailable=unavailable_reason(), provides={"landmarks21", "world_landmarks"})


@dataclass
class Hand:
    """One hand found in a frame, in MediaPipe image px."""

    landmarks: np.ndarray  # (21, 2) px
    world_m: np.ndarray  # (21, 3) metres, hand-centred
    presence: float
    left_score: float  # MediaPipe's "Left" probability (mirrored-image convention)
    next_roi: geo.Roi  # where to look in the next frame

    @property
    def side(self) -> str:
        """The subject's hand (MediaPipe's label is for a mirrored image)."""
        return hand_common.SIDE_OF_LABEL["Left" if self.left_score >= 0.5 else "Right"]

    @property
    def side_score(self) -> float:
        """The handedness model's confidence in `side`."""
        return max(self.left_score, 1.0 - self.left_score)


class OnnxHands:
    """One palm-detector and one landmark session; keeps the ROIs it is tracking."""

    def __init__(self, options: dict[str, Any], ctx: Any = None) -> None:
        hand_common.check_options(options, "onnx-hands")
        reason = unavailable_reason()
        if reason:
            raise PluginError(f"onnx-hands: {reason}")
        import onnxruntime as ort

        from edge_agent import models

        so = session_options(options["intra_op_threads"])
        palm_file, landmark_file = _model_files(options["model"])
        try:
            self._palm = ort.InferenceSession(str(models.model_path(palm_file)), so,
                                              providers=["CPUExecutionProvider"])
            self._landmark = ort.InferenceSession(str(models.model_path(landmark_file)), so,
                                                  providers=["CPUExecutionProvider"])
        except models.ModelMissing as exc:
            raise PluginError(f"onnx-hands: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - a corrupt file must say which and what to do
            raise PluginError(f"onnx-hands: cannot load {palm_file}/{landmark_file} "
                              f"({exc}); run edge-agent models provision --force") from None
        self.max_hands = options["max_hands"]
        self.tracking = options["tracking"]
        self.min_detection = options["min_detection_confidence"]
        self.min_presence = options["min_tracking_confidence"]
        self.hand = options["hand"]
        self._anchors = geo.ssd_anchor_centres()
        self._palm_crop = Crop(geo.PALM_INPUT_PX, cv2.BORDER_CONSTANT)
        self._landmark_crop = Crop(geo.LANDMARK_INPUT_PX, cv2.BORDER_REPLICATE)
        self._tracked: list[geo.Roi] = []
        self._shape: tuple[int, int] | None = None
        #: palm detector runs so far; tests and the benchmark read it
        self.palm_runs = 0

    # -- the detector protocol -------------------------------------------------------------

    def detect(self, frame: Frame) -> Keypoints2D:
        image = frame.image
        hand_common.check_image(image, "onnx-hands")
        hands = self.hands(image)
        out = Keypoints2D(t_ns=frame.t_ns, seq=frame.seq)
        chosen = pick_hand(hands, self.hand)
        if chosen is None:
            return out
        height, width = image.shape[:2]
        out.points = hand_common.keypoints(chosen.landmarks.tolist(), width=width,
                                           height=height, confidence=chosen.presence)
        out.world_mm = {name: tuple(p) for name, p in
                        zip(HAND_LANDMARKS, (chosen.world_m * 1e3).tolist())}
        out.hand, out.hand_score = chosen.side, chosen.side_score
        return out

    def close(self) -> None:
        self._tracked = []

    # -- the pipeline ----------------------------------------------------------------------

    def hands(self, image: np.ndarray) -> list[Hand]:
        """Every hand in a BGR image, tracking across calls when `tracking` is on."""
        shape = image.shape[:2]
        if shape != self._shape:
            self._tracked, self._shape = [], shape
        # Two tracked ROIs can settle on one hand (a hand passing over the other): one goes,
        # so that palm detection runs again and finds the other hand.
        rois = associate(self._tracked) if self.tracking else []
        if len(rois) < self.max_hands:
            for candidate in self.palm_rois(image):
                # a tracked hand wins over a new detection of the same hand (and a better
                # palm over a worse one)
                if all(geo.roi_iou(candidate, r) <= _SAME_HAND_IOU for r in rois):
                    rois.append(candidate)
            rois = rois[:self.max_hands]
        found = [h for h in (self.landmarks(image, roi) for roi in rois) if h is not None]
        self._tracked = [h.next_roi for h in found] if self.tracking else []
        return found

    def palm_rois(self, image: np.ndarray) -> list[geo.Roi]:
        """Palm detection on the letterboxed image → hand ROIs, best first."""
        self.palm_runs += 1
        height, width = image.shape[:2]
        box = geo.letterbox_roi(width, height)
        tensor = self._palm_crop(image, box)
        regressors, logits = self._palm.run(None, {"input": tensor})
        boxes, keypoints, scores = geo.decode_palms(regressors[0], logits[0], self._anchors,
                                                    self.min_detection)
        rois = []
        for merged, kps, score in geo.weighted_nms(boxes, keypoints, scores,
                                                   max_out=self.max_hands):
            centre = geo.tensor_to_image(merged[None, :2], box)[0]
            palm = geo.Palm(score, np.array([centre[0], centre[1], merged[2] * box.w,
                                             merged[3] * box.h]),
                            geo.tensor_to_image(kps, box))
            rois.append(geo.palm_roi(palm))
        return rois

    def landmarks(self, image: np.ndarray, roi: geo.Roi) -> Hand | None:
        """The landmark model on one ROI; None when the hand presence is below threshold."""
        tensor = self._landmark_crop(image, roi)
        raw, presence, left, world = self._landmark.run(None, {"input": tensor})
        presence = float(presence.reshape(-1)[0])
        if presence < self.min_presence:
            return None
        xy = geo.tensor_to_image(raw.reshape(21, 3)[:, :2] / geo.LANDMARK_INPUT_PX, roi)
        return Hand(landmarks=xy,
                    world_m=geo.rotate_world(world.reshape(21, 3), roi.rotation),
                    presence=presence, left_score=float(left.reshape(-1)[0]),
                    next_roi=geo.landmarks_roi(xy))


class Crop:
    """The (1, size, size, 3) BGR byte tensor of a ROI, as ImageToTensor makes it.

    The provisioned models take the crop's bytes as they are (their [0, 1] RGB normalisation is
    folded into the first convolution, which reads the channels-last bytes directly), so the
    crop is one affine warp into a buffer reused from frame to frame. The tensor is valid
    until the next call, which is all a session run needs.
    """

    def __init__(self, size: int, border: int) -> None:
        self.size, self.border = size, border
        self.tensor = np.empty((1, size, size, 3), np.uint8)

    def __call__(self, image: np.ndarray, roi: geo.Roi) -> np.ndarray:
        cv2.warpAffine(image, geo.crop_matrix(roi, self.size), (self.size, self.size),
                       dst=self.tensor[0], flags=cv2.INTER_LINEAR, borderMode=self.border,
                       borderValue=(0, 0, 0))
        return self.tensor


def associate(rois: list[geo.Roi]) -> list[geo.Roi]:
    """ROIs with every one that overlaps a later one dropped (AssociationNormRectCalculator:
    the later wins, and the survivors keep their order)."""
    out: list[geo.Roi] = []
    for roi in rois:
        out = [kept for kept in out if geo.roi_iou(roi, kept) <= _SAME_HAND_IOU]
        out.append(roi)
    return out


def pick_hand(hands: list[Hand], which: str) -> Hand | None:
    return hand_common.pick_hand(hands, which, side=lambda h: h.side,
                                 area_px2=lambda h: float(np.prod(np.ptp(h.landmarks, axis=0))))
