"""Service settings as frozen msgspec Structs: one home for every default, validated by ``msgspec.convert``.

Each service (the Khepera gateway, the tracker, virtual sensing, the fake lab, ...) has one settings
Struct. Its field defaults are the only defaults: the command line's defaults and help texts read
them (:func:`default`), a lab file's sections *are* those Structs (or their option sections), and a
launcher hands a child its settings whole, as a TOML file (:func:`write_settings`; the child's
``--settings FILE``), never as flags rendered from the values. Unknown keys are refused
(``forbid_unknown_fields``), constraints are ``msgspec.Meta`` bounds (NaN fails every bound), and the
rest is each Struct's ``__post_init__``: one line naming the key when something is wrong. Build
settings through :func:`convert`: a Struct constructed directly runs its
``__post_init__`` but not its ``Meta`` bounds.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Any, TypeVar

import msgspec

from schemas.keys import NAME_PATTERN

S = TypeVar("S", bound=msgspec.Struct)


class SettingsError(ValueError):
    """Settings that cannot be used, in one line naming the key (exit status 2 on the command line)."""


class Settings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The base of every service's settings: frozen, keyword-only, unknown keys refused."""


# Bounded numbers: a value outside is refused with the bound named (NaN is outside every bound).
Finite = Annotated[float, msgspec.Meta(ge=-1e9, le=1e9)]
Angle = Annotated[float, msgspec.Meta(ge=-2 * math.pi, le=2 * math.pi, description="[rad]")]
Sign = Annotated[int, msgspec.Meta(ge=-1, le=1)]
Seconds = Annotated[float, msgspec.Meta(gt=0, le=86_400.0, description="[s]")]
Endpoint = Annotated[str, msgspec.Meta(pattern=r"^.+:[0-9]{1,5}$", description="HOST:PORT")]
Name = Annotated[str, msgspec.Meta(pattern=NAME_PATTERN, description="a robot or swarm name: letters, digits, _ and -")]


def default(cls: type, name: str) -> Any:
    """The default of field ``name`` of settings class ``cls`` (a Struct, or a dataclass such as an agent's settings):
    what the command line shows and uses."""
    if dataclasses.is_dataclass(cls):
        f = {f.name: f for f in dataclasses.fields(cls)}[name]
        if f.default is not dataclasses.MISSING:
            return f.default
        if f.default_factory is not dataclasses.MISSING:
            return f.default_factory()
        raise KeyError(f"{cls.__name__}.{name} has no default")
    for f in msgspec.structs.fields(cls):
        if f.name == name:
            if f.default is not msgspec.NODEFAULT:
                return f.default
            if f.default_factory is not msgspec.NODEFAULT:
                return f.default_factory()
            raise KeyError(f"{cls.__name__}.{name} has no default")
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def convert(data: Any, cls: type[S], origin: str = "settings") -> S:
    """``data`` (a dict from TOML or from flags) as ``cls``, validated; SettingsError names ``origin`` and the key."""
    try:
        return msgspec.convert(data, cls, strict=False)
    except msgspec.ValidationError as exc:
        raise SettingsError(f"{origin}: {exc}") from None


def to_toml(obj: msgspec.Struct) -> str:
    """TOML text of settings (fields left at None are omitted: TOML has no null)."""
    from services.config.scenario import encode_toml

    return encode_toml(obj)


def write_settings(obj: msgspec.Struct, path: Path) -> Path:
    """Write ``obj`` as the settings file a child reads with ``--settings`` (owner-only: it may hold endpoints)."""
    path.write_text(to_toml(obj))
    path.chmod(0o600)
    return path


def load_raw(path: str | Path) -> dict[str, Any]:
    """A settings file's table, not yet validated (the command line may add to it); SettingsError if unreadable."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SettingsError(f"cannot read settings {p}: {exc.strerror}") from None
    try:
        raw = msgspec.toml.decode(data)
    except msgspec.DecodeError as exc:
        raise SettingsError(f"{p}: not valid TOML: {exc}") from None
    if not isinstance(raw, dict):
        raise SettingsError(f"{p}: expected a TOML table")
    return raw


def load_settings(path: str | Path, cls: type[S]) -> S:
    """Read a settings file written by :func:`write_settings` (or by hand); SettingsError names the file and the key."""
    return convert(load_raw(path), cls, str(path))


def check_finite(obj: object, *names: str) -> None:
    """For ``__post_init__``: ValueError unless every named float field (or every item of a tuple field) is finite."""
    for n in names:
        v = getattr(obj, n)
        items = v if isinstance(v, (tuple, list)) else (v,)
        for x in items:
            if x is not None and not math.isfinite(x):
                raise ValueError(f"`{n}` must be finite, got {v!r}")
