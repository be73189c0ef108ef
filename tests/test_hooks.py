"""Every hook spec has a docstring and a test named test_hook_<name> in this file (the
meta-tests fail otherwise, as datasette's do)."""

import inspect
import time
import types

import click
import pytest

from edge_agent import hookspecs
from edge_agent.config import ConfigError, plugin_table
from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option, PluginHost, StrictPluginError
from edge_agent.types import PluginError

HOOKS = [name for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
         if hasattr(fn, "edge_agent_spec")]


def test_there_are_hooks():
    assert "register_sources" in HOOKS and "trial_finished" in HOOKS


@pytest.mark.parametrize("name", HOOKS)
def test_hook_has_docstring(name):
    doc = getattr(hookspecs, name).__doc__
    assert doc and len(doc.strip()) > 20, f"hook {name} needs a docstring"


@pytest.mark.parametrize("name", HOOKS)
def test_hook_has_a_test(name):
    assert f"test_hook_{name}" in globals(), f"hook {name} has no test_hook_{name}"


def _module(name, **hooks):
    mod = types.ModuleType(name)
    for k, v in hooks.items():
        setattr(mod, k, hookimpl(v, specname=k))
    return mod


def _host_with(**hooks):
    host = PluginHost(strict=False)
    host.add(_module("testplug", **hooks), name="testplug", origin="tests-dist", version="9.9")
    return host


class _Thing:
    def __init__(self, options, ctx):
        self.options = options


@pytest.mark.parametrize("kind", ["source", "detector", "estimator", "trigger", "tracker", "exporter"])
def test_register_hooks_offer_providers_with_origin(kind):
    def impl(register):
        register(f"my-{kind}", _Thing, options={"x": Option(int, 3)}, summary="s")
    host = _host_with(**{f"register_{kind}s": impl})
    p = host.get(kind, f"my-{kind}")
    assert (p.origin, p.version, p.plugin) == ("tests-dist", "9.9", "testplug")
    assert p.create({}, None).options == {"x": 3}


def test_option_types_and_choices_are_checked_on_create():
    host = _host_with(register_sources=lambda register: register(
        "cam", _Thing, options={"mode": Option(str, "a", choices=("a", "b")), "n": Option(int, 1)}))
    p = host.get("source", "cam")
    assert p.create({"mode": "b"}, None).options == {"mode": "b", "n": 1}
    with pytest.raises(PluginError, match="cam: mode must be one of 'a', 'b', not 'c'"):
        p.create({"mode": "c"}, None)
    with pytest.raises(PluginError, match="cam: n: expected int, got str"):
        p.create({"n": "2"}, None)



@pytest.mark.parametrize("value, message", [
    (0.0, "cam: gain must be above 0 and at most 8, not 0.0"),
    (9, "cam: gain must be above 0 and at most 8, not 9"),
    (float("nan"), "cam: gain must be above 0 and at most 8, not nan"),
    (float("inf"), "cam: gain must be above 0 and at most 8, not inf"),
])
def test_option_bounds_are_checked_on_create_and_need_a_finite_value(value, message):
    host = _host_with(register_sources=lambda register: register(
        "cam", _Thing, options={"gain": Option(float, 1.0, above=0, at_most=8)}))
    p = host.get("source", "cam")
    assert p.create({"gain": 8}, None).options == {"gain": 8}
    with pytest.raises(PluginError, match=f"^{message}$"):
        p.create({"gain": value}, None)


def test_option_bounds_of_a_plugin_are_config_errors(tmp_path):
    host = _host_with(register_sources=lambda register: register(
        "cam", _Thing, options={"queue": Option(int, 4, at_least=1)}))
    with pytest.raises(ConfigError, match=r"\[source\] queue must be at least 1, not 0"):
        plugin_table({"plugin": "cam", "queue": 0}, "source", "source", host, "agent.toml")

def test_hook_register_sources():
    test_register_hooks_offer_providers_with_origin("source")


def test_hook_register_detectors():
    host = _host_with(register_detectors=lambda register: register(
        "d", _Thing, provides={"markers"}))
    assert host.get("detector", "d").provides == {"markers"}


def test_hook_register_estimators():
    host = _host_with(register_estimators=lambda register: register(
        "e", _Thing, requires={"markers"}, unavailable="needs foo"))
    p = host.get("estimator", "e")
    assert p.requires == {"markers"} and not p.available
    with pytest.raises(Exception, match="needs foo"):
        p.create({}, None)


def test_hook_register_triggers():
    test_register_hooks_offer_providers_with_origin("trigger")


def test_hook_register_trackers():
    test_register_hooks_offer_providers_with_origin("tracker")


def test_hook_register_exporters():
    test_register_hooks_offer_providers_with_origin("exporter")


def test_hook_register_commands():
    from edge_agent import cli

    group = click.Group("g")
    host = _host_with(register_commands=lambda cli: cli.add_command(click.Command("hello")))
    # a broken plugin's commands are missing, the other plugins' are there
    host.add(_module("badcmd", register_commands=lambda cli: 1 / 0), name="badcmd", origin="evil")
    cli.set_host(host)
    try:
        cli._add_commands(group)
    finally:
        cli.set_host(None)
    assert "hello" in group.commands
    assert [f.name for f in host.failures] == ["badcmd"]


def _recording_host(tmp_path, calls):
    import fakeplugins
    from edge_agent import config as config_mod

    host = PluginHost(strict=False)
    host.add(fakeplugins, name="fakeplugins", origin="tests")
    host.add(_module(
        "listener",
        session_started=lambda session, config: calls.append(("session_started", session.id, config["session"]["subject"])),
        trial_started=lambda trial: calls.append(("trial_started", trial.index, trial.status)),
        trial_finished=lambda trial, metrics: calls.append(("trial_finished", trial.index, trial.status, "peak_speed_mm_s" in metrics)),
        session_finished=lambda session: calls.append(("session_finished", session.id)),
    ), name="listener", origin="tests")
    start = time.monotonic_ns() + int(0.1e9)
    cfg = config_mod.parse({
        "store": {"path": str(tmp_path / "h.db")},
        "source": {"plugin": "scripted", "n_frames": 200, "start_ns": start, "go_s": [0.3]},
        "detector": {"plugin": "truth"}, "estimator": {"plugin": "truth"},
        "session": {"subject": "H", "trials": 1, "trial_duration_s": 1.2, "pre_roll_s": 0.2},
    }, host, base_dir=tmp_path)
    from edge_agent.recorder import Recorder
    Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)]).run()
    return calls


@pytest.fixture(scope="module")
def lifecycle_calls(tmp_path_factory):
    return _recording_host(tmp_path_factory.mktemp("hooks"), [])


def test_hook_session_started(lifecycle_calls):
    assert lifecycle_calls[0] == ("session_started", 1, "H")


def test_hook_trial_started(lifecycle_calls):
    assert ("trial_started", 1, "recording") in lifecycle_calls


def test_hook_trial_finished(lifecycle_calls):
    assert ("trial_finished", 1, "complete", True) in lifecycle_calls


def test_hook_session_finished(lifecycle_calls):
    assert lifecycle_calls[-1] == ("session_finished", 1)


# -- the plugin host itself ----------------------------------------------------------------


def test_broken_plugin_is_recorded_not_raised():
    host = PluginHost(strict=False)
    bad = _module("bad", register_sources=lambda register: 1 / 0)
    host.add(bad, name="bad", origin="evil-dist")
    assert host.failures[0].name == "bad" and "ZeroDivisionError" in host.failures[0].error
    rows = host.listing()
    assert rows[-1]["available"] is False and rows[-1]["origin"] == "evil-dist"


def test_misspelt_hook_is_caught_by_check_pending():
    host = PluginHost(strict=False)
    mod = types.ModuleType("typo")
    mod.register_sourcez = hookimpl(lambda register: None)
    host.add(mod, name="typo", origin="x")
    assert "register_sourcez" in host.failures[0].error


def test_strict_mode_raises(monkeypatch):
    monkeypatch.setenv("EDGE_AGENT_STRICT_PLUGINS", "1")
    host = PluginHost()
    with pytest.raises(StrictPluginError):
        host.add(_module("bad", register_sources=lambda register: 1 / 0), name="bad", origin="x")


def test_third_party_replaces_builtin_of_same_name():
    host = PluginHost(strict=False)
    host.add(_module("a", register_sources=lambda register: register("cam", _Thing)), name="a")
    host.add(_module("b", register_sources=lambda register: register("cam", _Thing, summary="new")),
             name="b", origin="other-dist")
    assert host.get("source", "cam").origin == "other-dist" and not host.failures


def test_third_party_plugin_named_as_a_builtin_replaces_it_whole():
    host = PluginHost(strict=False)
    host.add(_module("v4l2", register_sources=lambda register: register("v4l2", _Thing),
                     session_started=lambda session, config: 1 / 0), name="v4l2")
    host.add(_module("mine", register_sources=lambda register: register("v4l2", _Thing, summary="mine")),
             name="v4l2", origin="mycam")
    assert host.get("source", "v4l2").origin == "mycam" and not host.failures
    host.call_each("session_started", session=None, config={})  # the built-in's hook is gone
    assert not host.failures
    # two third-party plugins of one name still clash
    host.add(_module("again", register_sources=lambda register: None), name="v4l2", origin="x")
    assert "already loaded" in host.failures[0].error


def test_call_each_runs_every_implementation_past_a_broken_one():
    called = []
    host = PluginHost(strict=False)
    host.add(_module("good1", trial_finished=lambda trial, metrics: called.append(1)), name="good1")
    host.add(_module("bad", trial_finished=lambda trial: 1 / 0), name="bad", origin="evil-dist")
    host.add(_module("good2", trial_finished=lambda metrics: called.append(2)), name="good2")
    host.call_each("trial_finished", trial="t", metrics={})
    assert sorted(called) == [1, 2]
    assert [(f.name, f.origin) for f in host.failures] == [("bad", "evil-dist")]
    assert "ZeroDivisionError" in host.failures[0].error


def test_builtins_load_from_entry_points():
    host = PluginHost(strict=False)
    host.load_entrypoints()
    assert "json" in host.names("exporter")
    assert host.get("exporter", "json").origin == "builtin"


def test_broken_entry_point_is_recorded(monkeypatch):
    import importlib.metadata as md

    class EP:
        name, dist = "ghost", None

        def load(self):
            raise ImportError("no module named ghost")

    monkeypatch.setattr(md, "entry_points", lambda group: [EP()])
    host = PluginHost(strict=False)
    host.load_entrypoints()
    assert host.failures[0].name == "ghost" and "ghost" in host.failures[0].error


def test_strict_mode_failure_is_one_line_and_exit_1(monkeypatch, capsys):
    from edge_agent import cli

    def broken_host():
        raise StrictPluginError("plugin bad (evil) failed in load: ZeroDivisionError")

    monkeypatch.setattr(cli, "default_host", broken_host)
    cli.set_host(None)
    with pytest.raises(SystemExit) as exc:
        cli.main(["plugins"])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["edge-agent: error: plugin bad (evil) failed in load: "
                                        "ZeroDivisionError"]
