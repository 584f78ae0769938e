"""One registry mechanism for every plugin family.

A family (guides, likelihoods, dynamics, novelty scores, tasks) is a :class:`Registry`.
Built-in plugins register themselves with the :meth:`Registry.register` decorator when their
module is imported; the registry imports those modules on first lookup. Third-party packages
add plugins through the entry-point group named by the registry, e.g. in their pyproject::

    [project.entry-points."lgssm_ppl.likelihoods"]
    student_t = "my_pkg.likelihoods:StudentT"

A family may also resolve names of the form ``PREFIX:ID`` through a factory: the task
registry builds ``dmc:cartpole-swingup`` (any dm-control suite task) and ``gym:Pendulum-v1``
(a Gymnasium environment) on first lookup, as a plugin class bound to that name. Prefixed names
behave as registered ones (``get``, ``create``, ``in``), but ``names()`` lists only registered
names; :meth:`Registry.patterns` lists the prefixes.

An unknown name is an :class:`UnknownPluginError` that lists the known ones (for a prefixed
name, the factory's close matches).
"""
from __future__ import annotations

import difflib
import importlib
from importlib.metadata import entry_points
from typing import Any, Callable, Iterable, Mapping

__all__ = [
    "Registry",
    "UnknownPluginError",
    "GUIDES",
    "LIKELIHOODS",
    "DYNAMICS",
    "NOVELTY",
    "TASKS",
    "REGISTRIES",
    "observation_task",
]


class UnknownPluginError(KeyError):
    """Raised for a plugin name no registry entry or entry point provides."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly.
        return str(self.args[0])


class Registry:
    """Plugins of one family, looked up by name.

    Args:
        family: human name used in error messages ("likelihood").
        group: entry-point group third-party packages register under.
        builtin_modules: modules that register the built-in plugins when imported.
        prefixes: ``prefix -> (factory, pattern)``: a name ``prefix:ID`` is resolved by
            ``factory`` (``"module:function"``, imported on first use), called as
            ``function(ID, name)``; it returns the plugin, or raises
            :class:`UnknownPluginError` for an ID it does not know (listing close ones) or
            ``ValueError`` for one it cannot serve. ``pattern`` is how messages name the form
            (``"dmc:DOMAIN-TASK (any dm-control suite task)"``).
    """

    def __init__(self, family: str, group: str, builtin_modules: Iterable[str] = (),
                 prefixes: Mapping[str, tuple[str, str]] | None = None):
        self.family = family
        self.group = group
        self._builtin_modules = tuple(builtin_modules)
        self._prefixes = dict(prefixes or {})
        self._bound: dict[str, Any] = {}  # prefixed name -> the plugin its factory built
        self._plugins: dict[str, Any] = {}
        self._broken: dict[str, Exception] = {}  # built-in module -> why it failed to import
        self._loaded = False

    def register(self, name: str, obj: Any = None) -> Callable[[Any], Any] | Any:
        """Register ``obj`` under ``name``; usable as ``@REG.register("name")``."""
        if obj is None:
            return lambda o: self.register(name, o)
        existing = self._plugins.get(name)
        if existing is not None and existing is not obj:
            raise ValueError(
                f"{self.family} plugin {name!r} is already registered as {existing!r}; "
                f"choose another name for {obj!r}"
            )
        self._plugins[name] = obj
        return obj

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for module in self._builtin_modules:
            # one broken plugin module (a missing optional dependency, say) must not hide the
            # others; its error is reported when a name it would have provided is asked for
            try:
                importlib.import_module(module)
            except Exception as err:  # noqa: BLE001 - reported in get()
                self._broken[module] = err
        for ep in entry_points(group=self.group):
            if ep.name not in self._plugins:
                self._plugins[ep.name] = ep  # resolved lazily in get()

    def names(self) -> list[str]:
        """Sorted names of every known plugin, built-in and from entry points."""
        self._load()
        return sorted(self._plugins)

    def patterns(self) -> list[str]:
        """The prefixed forms this registry resolves, as messages name them
        (``"dmc:DOMAIN-TASK (any dm-control suite task)"``)."""
        return [pattern for _, pattern in self._prefixes.values()]

    def _prefixed(self, name) -> bool:
        """Whether ``name`` has the form ``PREFIX:ID`` of one of this registry's prefixes."""
        return isinstance(name, str) and ":" in name and name.partition(":")[0] in self._prefixes

    def _resolve_prefixed(self, name: str) -> Any:
        """The plugin the factory of ``name``'s prefix builds for it (built once)."""
        if name not in self._bound:
            prefix, _, ident = name.partition(":")
            module, _, function = self._prefixes[prefix][0].partition(":")
            if not ident:
                raise UnknownPluginError(f"{self.family} {name!r} names no id after "
                                         f"{prefix + ':'!r}; expected {self._prefixes[prefix][1]}")
            self._bound[name] = getattr(importlib.import_module(module), function)(ident, name)
        return self._bound[name]

    def get(self, name: str) -> Any:
        """The plugin registered as ``name``, or built for a prefixed ``name``."""
        self._load()
        if self._prefixed(name):
            return self._resolve_prefixed(name)
        if name not in self._plugins:
            broken = "".join(f" Built-in module {m} failed to import ({type(e).__name__}: {e})."
                             for m, e in self._broken.items())
            close = difflib.get_close_matches(str(name), self.names(), n=3)
            hint = f" did you mean {', '.join(map(repr, close))}?" if close else ""
            forms = "".join(f"; or {p}" for p in self.patterns())
            raise UnknownPluginError(
                f"unknown {self.family} {name!r};{hint} known {self.family} plugins: "
                f"{', '.join(self.names()) or '(none)'}{forms}. Third-party plugins register "
                f"under the entry-point group {self.group!r}.{broken}"
            )
        obj = self._plugins[name]
        if hasattr(obj, "load") and hasattr(obj, "group"):  # an EntryPoint
            obj = obj.load()
            self._plugins[name] = obj
        return obj

    def create(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Instantiate (call) the plugin ``name`` with the given arguments."""
        return self.get(name)(*args, **kwargs)

    def refresh(self) -> None:
        """Forget entry points seen so far and read them again (after installing a plugin)."""
        self._plugins = {k: v for k, v in self._plugins.items() if not hasattr(v, "group")}
        self._loaded = False

    def __contains__(self, name: str) -> bool:
        """Whether ``get(name)`` gives a plugin (a prefixed name its factory can build here)."""
        self._load()
        if self._prefixed(name):
            try:
                self._resolve_prefixed(name)
            except (UnknownPluginError, ValueError):
                return False
            return True
        return name in self._plugins

    def __repr__(self) -> str:
        return f"Registry({self.family!r}, group={self.group!r})"


GUIDES = Registry("guide", "lgssm_ppl.guides", ["lgssm_ppl.model"])
LIKELIHOODS = Registry("likelihood", "lgssm_ppl.likelihoods", ["lgssm_ppl.likelihoods"])
DYNAMICS = Registry("dynamics", "lgssm_ppl.dynamics", ["lgssm_ppl.dynamics"])
NOVELTY = Registry("novelty score", "lgssm_ppl.novelty", ["lgssm_ppl.novelty"])
TASKS = Registry("task", "lgssm_ppl.tasks", ["lgssm_ppl.tasks.pendulum", "lgssm_ppl.tasks.ur10"],
                 prefixes={
                     "dmc": ("lgssm_ppl.tasks.dmc:suite_task",
                             "dmc:DOMAIN-TASK (any dm-control suite task, e.g. "
                             "dmc:cartpole-swingup)"),
                     "gym": ("lgssm_ppl.tasks.gym_env:gym_task",
                             "gym:ENV_ID (a Gymnasium environment that renders rgb_array and "
                             "has a Box action space, e.g. gym:Pendulum-v1)"),
                 })

REGISTRIES = {
    "guide": GUIDES,
    "likelihood": LIKELIHOODS,
    "dynamics": DYNAMICS,
    "novelty": NOVELTY,
    "task": TASKS,
}


def observation_task(task_name: str) -> str:
    """The task whose frames and physics ``task_name`` shares (``pendulum_balance`` ->
    ``pendulum``): a model trained on one serves the other. An unknown name is returned as it
    is (the task lookup reports it where the task is built); so is a prefixed name
    (``dmc:cartpole-swingup``), whose adapter shares its frames with no other task."""
    try:
        task = TASKS.get(task_name)
    except (UnknownPluginError, ValueError):
        return task_name
    return task.observation_task or task_name
