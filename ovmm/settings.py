"""Typed settings of swappable components: one frozen dataclass per registered ``type``.

Every scenario section that names a component (``navigator``, ``placer``, ``planner``,
``follower``, ``policy``) is loaded into the settings class registered under its ``type`` in
that section's :class:`SettingsRegistry`: ``follower: {type: pose_tracking, timeout_s: 30}``
becomes a ``PoseTrackingFollowerSettings``. A settings class lists its fields (the component's
keyword arguments, with defaults), checks them against ``RANGES`` and ``CHOICES`` when built, and
the scenario loader reports an unknown type, an unknown field or a value out of range with the
file and the field. A new component registers its own settings class with its stage's
``register_*`` decorator, so adding one is one file.

A light module (no torch, no simulator): scenario validation imports it for every command.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass
from typing import ClassVar


class SettingsError(ValueError):
    """A setting out of its range or of an unknown value; ``field`` names the setting."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.detail = message


@dataclass(frozen=True)
class Settings:
    """Settings every component has: its ``type`` (the registry name).

    Subclasses add their component's settings as fields and their ranges in ``RANGES`` (field ->
    (min, max), None = unbounded; a tuple value is checked element by element) or ``CHOICES``
    (field -> allowed values).
    """

    type: str = ""
    RANGES: ClassVar[dict[str, tuple[float | None, float | None]]] = {}
    CHOICES: ClassVar[dict[str, tuple]] = {}

    def __post_init__(self):
        """Check every field against its range or choices."""
        for name, (lo, hi) in self.RANGES.items():
            value = getattr(self, name)
            if value is None:
                continue
            for v in value if isinstance(value, tuple) else (value,):
                if (lo is not None and v < lo) or (hi is not None and v > hi):
                    top = hi if hi is not None else "inf"
                    raise SettingsError(name, f"{value!r} is out of range [{lo}, {top}]")
        for name, allowed in self.CHOICES.items():
            if getattr(self, name) not in allowed:
                raise SettingsError(name, f"unknown value {getattr(self, name)!r}; allowed: {list(allowed)}")

    def kwargs(self) -> dict:
        """Every field but ``type``, by name (the component's keyword arguments)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "type"}

    def file_problems(self) -> dict[str, str]:
        """Field -> what is wrong with a file the settings name (checked when a scenario loads)."""
        return {}


class SettingsRegistry(dict):
    """Settings classes of one scenario section by ``type``; every entry subclasses ``base``.

    Args:
        section: The scenario section it loads (``follower``), named in errors.
        base: The section's settings base class (a scenario field's type).
        default: The type a section without ``type`` gets.
    """

    def __init__(self, section: str, base: type[Settings], default: str):
        super().__init__()
        self.section, self.base, self.default = section, base, default
        REGISTRIES[base] = self

    def register(self, name: str, cls: type[Settings] | None = None):
        """Register ``cls`` under ``name`` (a class decorator when ``cls`` is omitted)."""

        def wrap(cls):
            if not (isinstance(cls, type) and issubclass(cls, self.base)):
                raise TypeError(f"{self.section} settings for {name!r} must subclass {self.base.__name__}")
            if name in self and self[name] is not cls:
                raise ValueError(f"{self.section} settings {name!r} registered twice")
            self[name] = cls
            return cls

        return wrap(cls) if cls is not None else wrap

    def plain(self, name: str, component: type, base: type[Settings] | None = None) -> type[Settings]:
        """Register (and return) a settings class for ``name`` with no fields of its own."""
        cls = make_dataclass(f"{component.__name__}Settings", [("type", str, field(default=name))],
                             bases=(base or self.base,), frozen=True)
        return self.register(name, cls)

    def register_component(self, name: str, component: type, settings: type[Settings] | None = None,
                           base: type[Settings] | None = None) -> None:
        """Register a component's settings: ``settings``, or a class with only ``base``'s fields.

        What every stage's ``register_*`` decorator does; without ``settings``, an already
        registered class for ``name`` (the built-ins' light modules) is kept.
        """
        if settings is not None:
            self.register(name, settings)
        elif name not in self:
            self.plain(name, component, base)

    def lookup(self, name) -> type[Settings]:
        """The class for ``name``; an unknown one is a :class:`SettingsError` listing the valid names."""
        if not isinstance(name, str) or name not in self:
            raise SettingsError("type", f"unknown value {name!r}; allowed: {sorted(self)}")
        return self[name]


#: Section base class -> its registry (what the scenario loader dispatches on).
REGISTRIES: dict[type, SettingsRegistry] = {}
