"""Target profiles (target_profiles/*.toml): what compile needs to know about a target."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgevio.errors import UserError
from edgevio.resources import share_dir



@dataclass
class TargetProfile:
    name: str
    rounding: str
    alignment: int
    board: str              # firmware/boards/<board> the ELF is built for ("" = host only)
    memory: dict[str, dict[str, Any]] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict)


def profile_dir() -> Path:
    return share_dir("target_profiles")


def available() -> list[str]:
    return sorted(p.stem for p in profile_dir().glob("*.toml"))


def load(name: str) -> TargetProfile:
    """A shipped profile by name, or a profile file of the user's (a path ending in .toml)."""
    path = Path(name) if name.endswith(".toml") else profile_dir() / f"{name}.toml"
    if not path.is_file():
        if name.endswith(".toml"):
            raise UserError(f"target profile file {name} does not exist.")
        raise UserError(f"unknown target {name!r} (known: {', '.join(available())}, or a path to a .toml profile).")
    try:
        d = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"target profile {path} is not valid TOML ({exc}).") from None
    t = d.get("target", {})
    c = d.get("codegen", {})
    return TargetProfile(name=t.get("name", path.stem), rounding=t.get("rounding", "double"),
                         alignment=int(c.get("arena_alignment", 16)), board=c.get("board", ""),
                         memory=d.get("memory", {}), raw=d)


def region_use(target: TargetProfile, weight_bytes: int, arena_bytes: int) -> dict[str, dict[str, Any]]:
    """Weights and arena against the regions the profile's [codegen] names for them:
    per kind, the region, bytes needed, capacity (0 = unbounded), whether it fits, the share used."""
    codegen = target.raw.get("codegen", {})
    out = {}
    for kind, need in (("weights", weight_bytes), ("arena", arena_bytes)):
        region = codegen.get(f"{kind}_region")
        if not region:
            continue
        if region not in target.memory:
            raise UserError(f"target profile {target.name} names {kind}_region {region!r}, which is not one of its memory regions.")
        cap = int(target.memory[region].get("bytes", 0))
        out[kind] = {"region": region, "bytes": need, "capacity": cap, "fits": not cap or need <= cap,
                     "use": round(need / cap, 4) if cap else None}
    return out
