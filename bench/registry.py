"""Registries of datasets, attacks, defenses and predictors (models): plain dictionaries behind a small class.

Built-ins register themselves with the decorators in :mod:`trajrobust.api` when their module is
imported; third-party packages add entries through the entry-point groups
``trajrobust.datasets``, ``trajrobust.attacks``, ``trajrobust.defenses`` and ``trajrobust.models``. An entry point may
load a class (registered under its ``name`` attribute, or the entry point's name) or a module
whose import registers entries with the decorators. A plugin that fails to load gives a warning
naming it and the rest keep working; two entries with one name are an error.
"""

from __future__ import annotations

import importlib
import re
import warnings
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable, Generic, TypeVar

T = TypeVar("T")

BUILTIN = "built-in"
#: the registered predictor a run uses unless ``--model`` names another (its registered name)
DEFAULT_PREDICTOR = "lanegcn"
#: the defense every mitigation is measured against, and the benign model defenses start from
REFERENCE_DEFENSE = "original"
NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")


class RegistryError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; we want it plain
        return str(self.args[0])


@dataclass(frozen=True)
class Entry(Generic[T]):
    name: str
    obj: T
    source: str  # "built-in" or "<distribution> <version>"


class Registry(Generic[T]):
    def __init__(self, kind: str, group: str, builtin_modules: tuple[str, ...]):
        self.kind = kind  # "dataset", "attack", "defense"
        self.group = group
        self._builtin_modules = builtin_modules
        self._entries: dict[str, Entry[T]] = {}
        self._loaded = False
        self._loading_source: str | None = None
        self.plugin_warnings: list[str] = []

    # -- registration -------------------------------------------------------------------------
    def add(self, name: str, obj: T, source: str | None = None) -> T:
        source = source or self._loading_source or BUILTIN
        if not isinstance(name, str) or not NAME_RE.match(name):
            # names end up in file names, run tags and web pages: data, never paths or markup
            raise RegistryError(f"{self.kind} name {name!r} from {source} is not valid: lower-case letters, digits "
                                f"and '_', '.', '-', starting with a letter or digit")
        self._ensure_loaded()  # so a clash with a built-in is caught whenever it is registered
        if name in self._entries:
            prev = self._entries[name]
            if prev.obj is obj:
                return obj
            raise RegistryError(f"duplicate {self.kind} name {name!r}: registered by {prev.source} "
                                f"and again by {source}")
        self._entries[name] = Entry(name, obj, source)
        return obj

    # -- discovery ----------------------------------------------------------------------------
    def _ensure_loaded(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for mod in self._builtin_modules:
            importlib.import_module(mod)
        for ep in metadata.entry_points(group=self.group):
            dist = getattr(ep, "dist", None)
            source = printable(f"{dist.name} {dist.version}" if dist is not None else f"entry point {ep.value}")
            self._loading_source = source
            try:
                loaded = ep.load()
                if isinstance(loaded, type) or callable(loaded) and not hasattr(loaded, "__path__"):
                    if not any(e.obj is loaded for e in self._entries.values()):
                        self.add(getattr(loaded, "name", ep.name), loaded, source)
            except RegistryError:
                raise
            except Exception as exc:  # a broken plugin must not take the others down
                msg = printable(f"trajrobust: {self.kind} plugin {ep.name!r} from {source} failed to load "
                                f"({type(exc).__name__}: {exc}); skipping it")  # its text may hold escapes
                self.plugin_warnings.append(msg)
                warnings.warn(msg, RuntimeWarning, stacklevel=2)
            finally:
                self._loading_source = None

    # -- lookup -------------------------------------------------------------------------------
    def names(self) -> list[str]:
        self._ensure_loaded()
        return sorted(self._entries)

    def entries(self) -> list[Entry[T]]:
        self._ensure_loaded()
        return [self._entries[n] for n in sorted(self._entries)]

    def entry(self, name: str) -> Entry[T]:
        self._ensure_loaded()
        if name not in self._entries:
            raise RegistryError(f"unknown {self.kind} {name!r}; valid: {', '.join(self.names())}")
        return self._entries[name]

    def get(self, name: str) -> T:
        return self.entry(name).obj

    def source(self, name: str) -> str:
        return self.entry(name).source

    def __contains__(self, name: str) -> bool:
        self._ensure_loaded()
        return name in self._entries


DATASETS: Registry[Any] = Registry("dataset", "trajrobust.datasets", ("trajrobust.datasets.builtin",))
ATTACKS: Registry[Any] = Registry("attack", "trajrobust.attacks", ("trajrobust.attacks.builtin",))
DEFENSES: Registry[Any] = Registry("defense", "trajrobust.defenses", ("trajrobust.defenses.builtin",))
MODELS: Registry[Any] = Registry("model", "trajrobust.models", ("trajrobust.model.builtin",))

REGISTRIES = {"datasets": DATASETS, "attacks": ATTACKS, "defenses": DEFENSES, "models": MODELS}


def printable(text: str) -> str:
    """``text`` with control characters (an ANSI escape in a plugin's version string or docstring)
    written out as ``\\x1b``, so nothing a plugin declares can drive the terminal or a page."""
    return "".join(ch if ch.isprintable() or ch == " " else ch.encode("unicode_escape").decode("ascii")
                   for ch in str(text))


C = TypeVar("C", bound=type)


def registration_decorator(registry: Registry, base: type) -> Callable[[C], C]:
    """A class decorator that checks ``cls`` subclasses ``base`` and has a ``name``, then adds it."""
    def register(cls: C) -> C:
        if not (isinstance(cls, type) and issubclass(cls, base)):
            raise TypeError(f"{cls!r} must subclass trajrobust.api.{base.__name__}")
        if not getattr(cls, "name", None):
            raise TypeError(f"{cls.__name__} needs a class attribute `name`")
        registry.add(cls.name, cls)
        return cls
    return register
