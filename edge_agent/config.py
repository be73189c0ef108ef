"""The TOML config (DESIGN §8), validated up front so a typo fails before any device opens.

Every error is a `ConfigError` naming the file and the key; the CLI turns it into exit 2.
Plugin tables are checked against the options that their provider declared.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .kinematics import KinematicsParams
from .plugins import KINDS, Option, PluginHost
from .textfile import NotUtf8, read_text


class ConfigError(Exception):
    """Bad config: the message names the file and the key and is shown as is."""


@dataclass
class PluginChoice:
    plugin: str
    options: dict[str, Any]


@dataclass
class SessionSettings:
    subject: str = "anonymous"
    trials: int | None = None
    trial_duration_s: float = 6.0
    pre_roll_s: float = 1.0


@dataclass
class KioskSettings:
    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = None


@dataclass
class Config:
    path: Path | None
    base_dir: Path
    store_path: Path
    source: PluginChoice
    detector: PluginChoice
    estimator: PluginChoice
    triggers: list[PluginChoice] = field(default_factory=list)
    trackers: list[PluginChoice] = field(default_factory=list)
    kinematics: KinematicsParams = field(default_factory=KinematicsParams)
    session: SessionSettings = field(default_factory=SessionSettings)
    kiosk: KioskSettings = field(default_factory=KioskSettings)
    log_level: str = "INFO"
    raw: dict[str, Any] = field(default_factory=dict)

    def snapshot(self) -> dict[str, Any]:
        """The config as stored with each session: the parsed TOML, the store path resolved,
        and where the file was (`config_source`), which plugins' relative paths (a
        calibration, a video) are relative to."""
        return {**self.raw, "store": {"path": str(self.store_path)},
                "config_source": {"file": str(self.path.resolve()) if self.path else None,
                                  "dir": str(self.base_dir.resolve())}}


_TABLES = {"store", "source", "detector", "estimator", "kinematics", "session", "kiosk",
           "log", "trigger", "tracker"}
DEFAULT_STORE = "edge-agent.db"
_DEFAULT_PLUGINS = {"source": "synthetic", "detector": "color-markers", "estimator": "marker-depth"}


#: A cutoff at or above half the frame rate leaves a signal unfiltered (`kinematics.lowpass`);
#: this bound is half the fastest camera rate one could fit, 1000 fps.
_MAX_CUTOFF_HZ = 500.0
_KINEMATICS_BOUNDS = {
    "wrist_cutoff_hz": {"above": 0, "at_most": _MAX_CUTOFF_HZ},
    "digit_cutoff_hz": {"above": 0, "at_most": _MAX_CUTOFF_HZ},
    "sparc_cutoff_hz": {"above": 0, "at_most": _MAX_CUTOFF_HZ},
    "filter_order": {"at_least": 1, "at_most": 10},
    "max_gap_s": {"at_least": 0, "at_most": 60},
    "onset_speed_mm_s": {"above": 0, "at_most": 10_000},
    "onset_hold_s": {"at_least": 0, "at_most": 10},
}
#: The pre-roll's frames wait in memory for GO (55 MB a second at 640x480, 60 fps).
_SESSION_BOUNDS = {
    "trials": {"at_least": 1},
    "trial_duration_s": {"above": 0, "at_most": 3600},
    "pre_roll_s": {"at_least": 0, "at_most": 10},
}


def load(path: Path, host: PluginHost) -> Config:
    """Read and validate a config file."""
    return parse(read_toml(path), host, path=path, base_dir=path.resolve().parent)


def read_toml(path: Path) -> dict[str, Any]:
    try:
        text = read_text(path)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    except NotUtf8 as exc:
        raise ConfigError(str(exc)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def parse(raw: dict[str, Any], host: PluginHost, *, path: Path | None = None,
          base_dir: Path | None = None) -> Config:
    where = str(path) if path else "config"
    base_dir = base_dir or Path.cwd()
    unknown = set(raw) - _TABLES
    if unknown:
        raise ConfigError(f"{where}: unknown table [{sorted(unknown)[0]}] "
                          f"(known: {', '.join(sorted(_TABLES))})")

    store = _table(raw, "store", where)
    _check_keys(store, {"path": Option(str, DEFAULT_STORE)}, "store", where)
    store_path = Path(store.get("path", DEFAULT_STORE)).expanduser()
    if not store_path.is_absolute():
        store_path = base_dir / store_path

    choices = {kind: _plugin(raw, kind, host, where) for kind in ("source", "detector", "estimator")}
    _check_pair(host, choices["detector"].plugin, choices["estimator"].plugin, where)
    triggers = [plugin_table(t, "trigger", f"trigger[{i}]", host, where)
                for i, t in enumerate(_array(raw, "trigger", where))]
    trackers = [plugin_table(t, "tracker", f"tracker[{i}]", host, where)
                for i, t in enumerate(_array(raw, "tracker", where))]

    kin_raw = _table(raw, "kinematics", where)
    _check_keys(kin_raw, _dataclass_options(KinematicsParams, _KINEMATICS_BOUNDS),
                "kinematics", where)
    session_raw = _table(raw, "session", where)
    _check_keys(session_raw, _dataclass_options(SessionSettings, _SESSION_BOUNDS), "session",
                where)
    session = SessionSettings(**session_raw)
    kiosk_raw = _table(raw, "kiosk", where)
    _check_keys(kiosk_raw, _dataclass_options(KioskSettings), "kiosk", where)
    log_raw = _table(raw, "log", where)
    _check_keys(log_raw, {"level": Option(str, Config.log_level)}, "log", where)
    level = log_raw.get("level", Config.log_level).upper()
    if level not in ("DEBUG", "INFO", "WARNING", "ERROR"):
        raise ConfigError(f"{where}: [log] level must be DEBUG, INFO, WARNING or ERROR")

    return Config(
        path=path, base_dir=base_dir, store_path=store_path,
        source=choices["source"], detector=choices["detector"], estimator=choices["estimator"],
        triggers=triggers, trackers=trackers,
        kinematics=KinematicsParams(**kin_raw), session=session,
        kiosk=KioskSettings(**kiosk_raw), log_level=level, raw=raw,
    )


def check_pair(host: PluginHost, detector: str, estimator: str) -> None:
    """Raise ConfigError when `estimator` needs a feature that `detector` does not provide."""
    _check_pair(host, detector, estimator, "config")


def _check_pair(host: PluginHost, detector: str, estimator: str, where: str) -> None:
    det, est = host.get("detector", detector), host.get("estimator", estimator)
    missing = est.requires - det.provides
    if missing:
        raise ConfigError(
            f"{where}: estimator {estimator!r} needs {', '.join(sorted(missing))}, which detector "
            f"{detector!r} does not provide (it provides: {', '.join(sorted(det.provides)) or 'nothing'})")


def _plugin(raw: dict, kind: str, host: PluginHost, where: str) -> PluginChoice:
    table = _table(raw, kind, where)
    if "plugin" not in table:
        table = {"plugin": _DEFAULT_PLUGINS[kind], **table}
    return plugin_table(table, kind, kind, host, where)


def plugin_table(table: Any, kind: str, label: str, host: PluginHost, where: str) -> PluginChoice:
    """Validate one plugin table on its own (tools such as calibration need only a few
    tables of a config, before a recording config could be complete)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{label}] must be a table")
    name = table.get("plugin")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: [{label}] needs plugin = \"NAME\" "
                          f"(available: {', '.join(host.names(kind)) or 'none'})")
    if name not in host.providers[kind]:
        raise ConfigError(f"{where}: [{label}] plugin: unknown {kind} {name!r} "
                          f"(available: {', '.join(host.names(kind)) or 'none'})")
    provider = host.get(kind, name)
    options = {k: v for k, v in table.items() if k != "plugin"}
    _check_keys(options, provider.options, label, where, plugin=name)
    missing = [k for k, o in provider.options.items() if o.required and k not in options]
    if missing:
        raise ConfigError(f"{where}: [{label}] {missing[0]}: required by {kind} {name!r}")
    return PluginChoice(name, options)


def _check_keys(table: dict, schema: dict[str, Option], label: str, where: str,
                plugin: str | None = None) -> None:
    for key, value in table.items():
        if key not in schema:
            owner = f" for {plugin!r}" if plugin else ""
            raise ConfigError(f"{where}: [{label}] unknown key {key!r}{owner} "
                              f"(known: {', '.join(sorted(schema)) or 'none'})")
        problem = schema[key].problem(key, value)
        if problem:
            raise ConfigError(f"{where}: [{label}] {problem}")


def _table(raw: dict, name: str, where: str) -> dict:
    value = raw.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: [{name}] must be a table, not {type(value).__name__}")
    return dict(value)


def _array(raw: dict, name: str, where: str) -> list:
    value = raw.get(name, [])
    if isinstance(value, dict):
        raise ConfigError(f"{where}: {name} must be an array of tables: write [[{name}]]")
    if not isinstance(value, list):
        raise ConfigError(f"{where}: {name} must be an array of tables")
    return value


def _dataclass_options(cls: type, bounds: dict[str, dict[str, float]] | None = None,
                       ) -> dict[str, Option]:
    """The fields of a settings dataclass as options, with `bounds` (Option's keywords) on
    the numeric ones where a value outside would pass the type check and fail later."""
    hints = {"float": float, "int": int, "str": str, "bool": bool}
    out = {}
    for f in dataclasses.fields(cls):
        t = hints.get(str(f.type).split(" ")[0].split("|")[0].strip(), str)
        out[f.name] = Option(t, f.default, **(bounds or {}).get(f.name, {}))
    return out


__all__ = ["Config", "ConfigError", "PluginChoice", "SessionSettings", "load", "parse", "check_pair",
           "plugin_table", "read_toml", "KINDS"]
