"""Hook specifications: the only way plugins talk to the core.

Grouped by lifecycle, as pytest's hookspec.py is. Provider hooks take a `register` callback
(as llm's `register_models(register)` does) so one plugin module can offer several providers
and the core learns, per provider, which plugin and distribution it came from. Every hook here
must have a docstring and a test that calls it (tests/test_hooks.py checks both).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    import click

    from .plugins import Register
    from .types import SessionInfo, TrialInfo

PROJECT = "edge_agent"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


# -- providers: called once when the plugin host starts ---------------------------------------


@hookspec
def register_sources(register: "Register") -> None:
    """Offer frame sources (cameras, files, synthetic scenes).

    Called once at start-up. Call ``register(name, factory, options=..., summary=...)`` for each
    source; ``factory(options: dict, ctx: PluginContext)`` must return an object with
    ``open()``, ``read(timeout_s) -> Frame | None`` and ``close()`` (``types.Source``). Pass
    ``unavailable="reason"`` when a dependency is missing so users see why.
    """


@hookspec
def register_detectors(register: "Register") -> None:
    """Offer keypoint detectors.

    Called once at start-up. The factory returns a ``types.Detector``; ``provides`` names the
    features its keypoints carry (``"markers"``: ball centres with radii; ``"landmarks21"``:
    MediaPipe's 21 hand landmarks; ``"world_landmarks"``: metric hand-frame points) so the
    core can reject an estimator that needs something this detector does not give.
    """


@hookspec
def register_estimators(register: "Register") -> None:
    """Offer 3D estimators.

    Called once at start-up. The factory returns a ``types.Estimator``; ``requires`` lists the
    detector features it needs (see ``register_detectors``). An estimator must leave a point
    out rather than invent it.
    """


@hookspec
def register_triggers(register: "Register") -> None:
    """Offer trigger devices (GO cue, TTL sync).

    Called once at start-up. The factory returns a ``types.Device``; once started it reports
    events through ``ctx.emit_event`` and raw clock observations through
    ``ctx.emit_clock_pair``. It may also offer ``send_go()`` so the host can give the cue.
    """


@hookspec
def register_trackers(register: "Register") -> None:
    """Offer EM trackers or imported EM recordings.

    Called once at start-up. The factory returns a ``types.Device`` that reports samples
    through ``ctx.emit_sample`` (host clock, mm, sensors already mapped to keypoint names) and
    clock observations through ``ctx.emit_clock_pair``.
    """


@hookspec
def register_exporters(register: "Register") -> None:
    """Offer session exporters, chosen by ``edge-agent export --format NAME``.

    Called once at start-up. The factory returns a ``types.Exporter`` whose
    ``export(session_export, out)`` writes the session export (DESIGN §8) to ``out``.
    """


@hookspec
def register_commands(cli: "click.Group") -> None:
    """Add sub-commands to the ``edge-agent`` command line.

    Called once when the CLI is built, with the top-level click group.
    """


# -- recording lifecycle: called by the recorder, in its thread -------------------------------


@hookspec
def session_started(session: "SessionInfo", config: dict[str, Any]) -> None:
    """A session row exists and its devices are open; ``config`` is the stored snapshot."""


@hookspec
def trial_started(trial: "TrialInfo") -> None:
    """A trial row exists (status ``recording``); its span starts ``pre_roll_s`` before GO."""


@hookspec
def trial_finished(trial: "TrialInfo", metrics: dict[str, float | None]) -> None:
    """A trial is stored with its final status; ``metrics`` is empty unless ``complete``."""


@hookspec
def session_finished(session: "SessionInfo") -> None:
    """The session ended (trial count reached, stop or SIGTERM) and every write is committed."""
