"""Plugin host: loads built-in and third-party plugins and keeps their providers by name.

Built-ins are the entry points of the ``edge-agent`` distribution itself (pyproject's
``[project.entry-points.edge_agent]`` table is their one list), so the core never imports a
plugin and any of them can be removed or replaced by another package. Each entry point is
loaded on its own: a broken one is recorded and shown by ``edge-agent plugins`` instead of
taking the agent down, unless ``EDGE_AGENT_STRICT_PLUGINS=1``.
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

import pluggy

from . import hookspecs
from .types import PluginContext, PluginError

log = logging.getLogger(__name__)

BUILTIN_DIST = "edge-agent"
KINDS = ("source", "detector", "estimator", "trigger", "tracker", "exporter")
_HOOK_OF_KIND = {kind: f"register_{kind}s" for kind in KINDS}
_MISSING = object()


@dataclass(frozen=True)
class Option:
    """One plugin option as it may appear in the config table of that plugin.

    `choices` lists the allowed values of an enumerated option, and `at_least`/`above`/
    `at_most` bound a numeric value; the config and `Provider.create` both check type, choices
    and bounds, so a plugin need not repeat them. A bounded value must also be finite: nan or
    inf would pass any type check and fail only mid-recording (a filter of order -1 in scipy,
    1e300 s as nanoseconds in SQLite).
    """

    type: type | tuple[type, ...]
    default: Any = _MISSING
    help: str = ""
    choices: tuple[Any, ...] | None = None
    at_least: float | None = None
    above: float | None = None
    at_most: float | None = None

    @property
    def required(self) -> bool:
        return self.default is _MISSING

    def problem(self, name: str, value: Any) -> str | None:
        """What is wrong with `value` for this option (None when it is fine)."""
        if value is None and not self.required and self.default is None:
            return None
        types = self.type if isinstance(self.type, tuple) else (self.type,)
        if not any(_is(value, t) for t in types):
            names = " or ".join(t.__name__ for t in types)
            return f"{name}: expected {names}, got {type(value).__name__} {value!r}"
        if self.choices is not None and value not in self.choices:
            return (f"{name} must be one of {', '.join(map(repr, self.choices))}, "
                    f"not {value!r}")
        if self._bounds() and _is(value, float) and not self._within(value):
            return f"{name} must be {' and '.join(self._bounds())}, not {value!r}"
        return None

    def _bounds(self) -> list[str]:
        return [f"{word} {bound:g}" for word, bound in (("at least", self.at_least),
                                                       ("above", self.above),
                                                       ("at most", self.at_most))
                if bound is not None]

    def _within(self, value: float) -> bool:
        return (math.isfinite(value)
                and (self.at_least is None or value >= self.at_least)
                and (self.above is None or value > self.above)
                and (self.at_most is None or value <= self.at_most))


def _is(value: Any, t: type) -> bool:
    if t is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if t is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, t)


@dataclass
class Provider:
    """A named source/detector/... offered by a plugin."""

    name: str
    kind: str
    factory: Callable[[dict[str, Any], PluginContext], Any]
    options: dict[str, Option] = field(default_factory=dict)
    summary: str = ""
    unavailable: str | None = None
    provides: frozenset[str] = frozenset()
    requires: frozenset[str] = frozenset()
    plugin: str = ""
    origin: str = "builtin"
    version: str = ""

    @property
    def available(self) -> bool:
        return self.unavailable is None

    def defaults(self) -> dict[str, Any]:
        return {k: o.default for k, o in self.options.items() if not o.required}

    def create(self, options: dict[str, Any], ctx: PluginContext) -> Any:
        if self.unavailable:
            raise PluginUnavailable(f"{self.kind} {self.name!r} is unavailable: {self.unavailable}")
        for key, value in options.items():
            option = self.options.get(key)
            problem = option.problem(key, value) if option else None
            if problem:
                raise PluginError(f"{self.name}: {problem}")
        return self.factory({**self.defaults(), **options}, ctx)


class Register(Protocol):
    def __call__(
        self,
        name: str,
        factory: Callable[[dict[str, Any], PluginContext], Any],
        *,
        options: dict[str, Option] | None = None,
        summary: str = "",
        unavailable: str | None = None,
        provides: Iterable[str] = (),
        requires: Iterable[str] = (),
    ) -> None: ...


@dataclass(frozen=True)
class LoadFailure:
    name: str
    origin: str
    error: str


class PluginUnavailable(Exception):
    pass


def call_plugin(kind: str, name: str, call: Callable[..., Any], *args: Any) -> Any:
    """`call(*args)`, where anything a plugin raises but `PluginError` becomes one naming the
    plugin and the error: a careless third-party plugin's ValueError ends a command with one
    line, not a traceback, wherever the core calls it."""
    try:
        return call(*args)
    except PluginError:
        raise
    except Exception as exc:  # noqa: BLE001 - any error of a third-party plugin
        raise PluginError(f"{kind} {name!r} failed: {type(exc).__name__}: {exc}") from exc


class StrictPluginError(Exception):
    pass


def strict_from_env() -> bool:
    return os.environ.get("EDGE_AGENT_STRICT_PLUGINS", "") not in ("", "0", "false", "no")


class PluginHost:
    """The pluggy manager plus the providers that the register_* hooks offered."""

    def __init__(self, *, strict: bool | None = None) -> None:
        self.strict = strict_from_env() if strict is None else strict
        self.pm = pluggy.PluginManager(hookspecs.PROJECT)
        self.pm.add_hookspecs(hookspecs)
        self.failures: list[LoadFailure] = []
        self.providers: dict[str, dict[str, Provider]] = {kind: {} for kind in KINDS}
        self._origin: dict[str, tuple[str, str]] = {}  # plugin name -> (origin, version)

    # -- loading ---------------------------------------------------------------------------

    def load_entrypoints(self, group: str = hookspecs.PROJECT) -> None:
        """Load every entry point of `group`, built-ins first, each on its own."""
        eps = sorted(
            importlib.metadata.entry_points(group=group),
            key=lambda ep: (_dist_name(ep) != BUILTIN_DIST, _dist_name(ep), ep.name),
        )
        for ep in eps:
            dist = _dist_name(ep)
            origin = "builtin" if dist == BUILTIN_DIST else dist
            version = ep.dist.version if ep.dist else ""
            try:
                obj = ep.load()
                self.add(obj, name=ep.name, origin=origin, version=version)
            except StrictPluginError:
                raise
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop the agent
                self._fail(ep.name, origin, exc)

    def add(self, plugin: object, *, name: str, origin: str = "builtin", version: str = "") -> None:
        """Register one plugin object (a module or an instance with hookimpls).

        A third-party plugin named as a built-in one replaces it, hooks and providers, so a
        package can take over a built-in without the core or the config changing.
        """
        if self.pm.has_plugin(name):
            if self._origin.get(name, ("",))[0] != "builtin" or origin == "builtin":
                self._fail(name, origin, ValueError(f"a plugin named {name!r} is already loaded"))
                return
            log.info("plugin %r from %s replaces the built-in one", name, origin)
            self.pm.unregister(name=name)
            for offered in self.providers.values():
                for provider_name in [n for n, p in offered.items() if p.plugin == name]:
                    del offered[provider_name]
        try:
            self.pm.register(plugin, name=name)
            self.pm.check_pending()
        except Exception as exc:  # noqa: BLE001
            if self.pm.is_registered(plugin):
                self.pm.unregister(plugin)
            self._fail(name, origin, exc)
            return
        self._origin[name] = (origin, version or _version_of(plugin))
        for kind in KINDS:
            self._collect(kind, name, plugin)

    def _collect(self, kind: str, plugin_name: str, plugin: object) -> None:
        caller = getattr(self.pm.hook, _HOOK_OF_KIND[kind])
        impls = [i for i in caller.get_hookimpls() if i.plugin is plugin]
        origin, version = self._origin[plugin_name]
        for impl in impls:
            def register(name, factory, *, options=None, summary="", unavailable=None,
                         provides=(), requires=(), _kind=kind):
                self._offer(Provider(
                    name=name, kind=_kind, factory=factory, options=dict(options or {}),
                    summary=summary, unavailable=unavailable, provides=frozenset(provides),
                    requires=frozenset(requires), plugin=plugin_name, origin=origin,
                    version=version,
                ))
            try:
                impl.function(register=register)
            except Exception as exc:  # noqa: BLE001
                self._fail(plugin_name, origin, exc)

    def _offer(self, provider: Provider) -> None:
        existing = self.providers[provider.kind].get(provider.name)
        if existing is not None:
            if existing.origin == "builtin" and provider.origin != "builtin":
                log.info("%s %r from %s replaces the built-in one", provider.kind,
                         provider.name, provider.origin)
            else:
                self._fail(provider.plugin, provider.origin, ValueError(
                    f"{provider.kind} {provider.name!r} is already offered by {existing.origin}"))
                return
        self.providers[provider.kind][provider.name] = provider

    def call_each(self, hook: str, **kwargs: Any) -> None:
        """Call every plugin's implementation of `hook` on its own, in pluggy's order.

        A plain hook call stops at the first implementation that raises, so one broken
        third-party listener or command would silence every plugin after it. Here its
        failure is recorded like a load failure, and the others still run.
        """
        for impl in reversed(getattr(self.pm.hook, hook).get_hookimpls()):
            try:
                impl.function(**{arg: kwargs[arg] for arg in impl.argnames})
            except Exception as exc:  # noqa: BLE001 - one plugin must not stop the others
                self._fail(impl.plugin_name, self._origin.get(impl.plugin_name, ("",))[0],
                           exc, during=hook)

    def _fail(self, name: str, origin: str, exc: BaseException, *, during: str = "load") -> None:
        error = f"{type(exc).__name__}: {exc}"
        self.failures.append(LoadFailure(name, origin, error))
        log.warning("plugin %s (%s) failed in %s: %s", name, origin, during, error)
        if self.strict:
            raise StrictPluginError(f"plugin {name} ({origin}) failed in {during}: {error}") from exc

    # -- lookup ----------------------------------------------------------------------------

    def get(self, kind: str, name: str) -> Provider:
        try:
            return self.providers[kind][name]
        except KeyError:
            raise KeyError(f"unknown {kind} {name!r}; available: {', '.join(self.names(kind))}") from None

    def names(self, kind: str) -> list[str]:
        return sorted(self.providers[kind])

    def listing(self) -> list[dict[str, Any]]:
        """What `edge-agent plugins` shows: every provider, then every failed plugin."""
        rows = [
            {"name": p.name, "kind": p.kind, "origin": p.origin, "version": p.version,
             "available": p.available, "error": p.unavailable, "plugin": p.plugin,
             "summary": p.summary}
            for kind in KINDS for p in sorted(self.providers[kind].values(), key=lambda p: p.name)
        ]
        rows += [
            {"name": f.name, "kind": None, "origin": f.origin, "version": "", "available": False,
             "error": f.error, "plugin": f.name, "summary": "failed to load"}
            for f in self.failures
        ]
        return rows

    @property
    def hook(self) -> Any:
        return self.pm.hook


def default_host(*, strict: bool | None = None) -> PluginHost:
    host = PluginHost(strict=strict)
    host.load_entrypoints()
    return host


def _dist_name(ep: importlib.metadata.EntryPoint) -> str:
    return ep.dist.metadata["Name"] if ep.dist is not None else ""


def _version_of(plugin: object) -> str:
    return str(getattr(plugin, "__version__", ""))
