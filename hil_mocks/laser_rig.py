"""A simulated laser-calibration rig: an EM-tracked laser pointer, planes, and a camera.

The tool follows the calibration protocol on its own clock (per orientation a start pose and
three translations of three positions each, holding still at every pose and moving between
poses), the tracker reports its pose as a tracker plugin does (reader thread, host clock,
``ctx.emit_sample``) and the camera renders the laser dot where the seed chapter's geometry
puts it on a textured, unevenly lit plane. ``LaserRig.plugin()`` returns a plugin object that
offers the source ``laser-rig-camera`` and the tracker ``laser-rig-em``, so ``calibrate
laser-collect`` can be run against it with an ordinary config; ``truth`` holds the true
parameters (DESIGN §10 layout) for checking the calibration that follows.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from edge_agent.calibration import laser as L
from edge_agent.calibration import laser_sim
from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import ClockPair, Frame, PluginContext, SourceEnded, TrackerSample


class LaserRig:
    def __init__(self, *, n_planes: int = 2, orientations_per_plane: int = 2, hold_s: float = 0.3,
                 hold_frames: int = 12, move_s: float = 0.1, seed: int = 0,
                 tracker_hz: float = 200.0, fps: float = 60.0,
                 position_noise_mm: float = 0.02) -> None:
        self.truth = laser_sim.seed_truth(n_planes)
        self.n_planes = n_planes
        self.size = laser_sim.IMAGE_SIZE
        rng = np.random.default_rng(seed)
        # (plane, R, p) per hold, in protocol order
        self.holds = [(k, R, p) for k, R, P in laser_sim.protocol_poses(
            self.truth, n_planes, orientations_per_plane, rng) for p in P]
        self.hold_s, self.hold_frames, self.move_s = hold_s, hold_frames, move_s
        self.tracker_hz, self.fps = tracker_hz, fps
        self.position_noise_mm = position_noise_mm
        self.rng = np.random.default_rng(seed + 1)
        self._lock = threading.Lock()
        self._phase: str | None = None  # hold, move, done
        self._since_ns = 0
        self._index = 0
        self._frames = 0
        self._background = self._render_background(np.random.default_rng(seed + 2))

    # -- the script --------------------------------------------------------------------------
    #
    # A hold ends once it lasted `hold_s` and the camera delivered `hold_frames` frames during
    # it, so a slow reader (a loaded test machine) sees every pose instead of missing some.

    def start_clock(self) -> None:
        with self._lock:
            if self._phase is None:
                self._phase, self._since_ns, self._frames = "hold", time.monotonic_ns(), 0

    def _advance(self, now_ns: int) -> None:
        if self._phase == "hold":
            if (now_ns - self._since_ns) / 1e9 >= self.hold_s and self._frames >= self.hold_frames:
                # after the last hold there is nowhere to move to: the protocol is done
                last = self._index + 1 >= len(self.holds)
                self._phase, self._since_ns = ("done" if last else "move"), now_ns
        elif self._phase == "move" and (now_ns - self._since_ns) / 1e9 >= self.move_s:
            self._index += 1
            self._phase, self._since_ns, self._frames = "hold", now_ns, 0

    def pose_at(self, t_ns: int) -> tuple[int, np.ndarray, np.ndarray]:
        """(plane, R_BE, p_BE) at host time t_ns: holding, or moving linearly to the next."""
        self.start_clock()
        with self._lock:
            self._advance(t_ns)
            k, R, p = self.holds[self._index]
            if self._phase != "move":
                return k, R, p
            f = min(1.0, (t_ns - self._since_ns) / 1e9 / self.move_s)
            k2, R2, p2 = self.holds[self._index + 1]
        return (k, R if f < 0.5 else R2, p + f * (p2 - p))

    def frame_shown(self, t_ns: int) -> None:
        with self._lock:
            self._advance(t_ns)
            if self._phase == "hold":
                self._frames += 1

    def finished(self, t_ns: int) -> bool:
        with self._lock:
            return self._phase == "done" and (t_ns - self._since_ns) / 1e9 > 0.5

    # -- the camera --------------------------------------------------------------------------

    def _render_background(self, rng: np.random.Generator) -> np.ndarray:
        import cv2

        w, h = self.size
        coarse = cv2.resize(rng.normal(0, 1, (10, 14)).astype(np.float32), (w, h),
                            interpolation=cv2.INTER_CUBIC)
        fine = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 1.5)
        base = 100 + 20 * coarse + 12 * fine
        yy, xx = np.mgrid[0:h, 0:w]
        light = 0.6 + 0.6 * xx / w
        return np.stack([base * 0.92, base * 0.97, base * 1.03], axis=-1) * light[..., None]

    def spot_px(self, t_ns: int) -> np.ndarray:
        k, R, p = self.pose_at(t_ns)
        uv, _, _ = L.project(self.truth, R[None], p[None], np.array([k]), self.n_planes)
        return uv[0]

    def render(self, t_ns: int) -> np.ndarray:
        u, v = self.spot_px(t_ns)
        img = self._background.copy()
        r = 8
        x0, y0 = int(round(u)), int(round(v))
        h, w = img.shape[:2]
        xa, xb, ya, yb = max(0, x0 - r), min(w, x0 + r + 1), max(0, y0 - r), min(h, y0 + r + 1)
        if xa < xb and ya < yb:
            ys, xs = np.mgrid[ya:yb, xa:xb]
            g = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 1.6 ** 2))
            img[ya:yb, xa:xb] += g[..., None] * np.array([25.0, 35.0, 170.0])
        img += self.rng.normal(0, 2.0, img.shape)
        return np.clip(img, 0, 255).astype(np.uint8)

    # -- the plugin ----------------------------------------------------------------------------

    def plugin(self) -> Any:
        rig = self

        class RigPlugin:
            @hookimpl
            def register_sources(self, register):
                register("laser-rig-camera", lambda options, ctx: RigCamera(rig, ctx),
                         summary="simulated camera of the laser calibration rig")

            @hookimpl
            def register_trackers(self, register):
                register("laser-rig-em", lambda options, ctx: RigTracker(rig, options, ctx),
                         options={"sensor": Option(str, "laser", "name the tool sensor reports")},
                         summary="simulated EM sensor on the rig's laser pointer")

        return RigPlugin()


class RigCamera:
    def __init__(self, rig: LaserRig, ctx: PluginContext) -> None:
        self.rig = rig
        self.seq = 0
        self.next_ns = 0

    def open(self) -> None:
        self.rig.start_clock()
        self.next_ns = time.monotonic_ns()

    def read(self, timeout_s: float) -> Frame | None:
        now = time.monotonic_ns()
        if self.rig.finished(now):
            raise SourceEnded()
        wait_s = (self.next_ns - now) / 1e9
        if wait_s > timeout_s:
            time.sleep(timeout_s)
            return None
        if wait_s > 0:
            time.sleep(wait_s)
        self.next_ns = max(self.next_ns, time.monotonic_ns()) + int(1e9 / self.rig.fps)
        t_ns = time.monotonic_ns()
        frame = Frame(image=self.rig.render(t_ns), t_ns=t_ns, seq=self.seq)
        self.rig.frame_shown(t_ns)
        self.seq += 1
        return frame

    def close(self) -> None:
        pass


class RigTracker:
    def __init__(self, rig: LaserRig, options: dict[str, Any], ctx: PluginContext) -> None:
        self.rig, self.ctx, self.sensor = rig, ctx, options["sensor"]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.rig.start_clock()
        self._thread = threading.Thread(target=self._run, name="laser-rig-em", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.rig.tracker_hz
        n = 0
        while not self._stop.wait(period):
            t_ns = time.monotonic_ns()
            _, R, p = self.rig.pose_at(t_ns)
            p = p + self.rig.rng.normal(0, self.rig.position_noise_mm, 3)
            q = L.matrix_to_quat(R)
            self.ctx.emit_sample(TrackerSample(self.sensor, t_ns, n, *map(float, p),
                                               *map(float, q)))
            self.ctx.emit_clock_pair(ClockPair("laser-rig-em", float(n), t_ns))
            n += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)


def spot_error_px(rig: LaserRig, samples: L.LaserSamples) -> np.ndarray:
    """How far each recorded spot is from where the true geometry puts it (px)."""
    uv, _, _ = L.project(rig.truth, samples.R_BE, samples.p_BE_mm, samples.plane, rig.n_planes)
    return np.linalg.norm(uv - samples.uv_px, axis=1)


__all__ = ["LaserRig", "spot_error_px"]
