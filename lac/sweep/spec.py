"""Sweep specs (TOML): environments x presets x [grid] overrides x [[variants]] x seeds -> cells with resolved configs.

Every error a spec can have is raised here, before any run starts. See `lac.sweep.engine` for the format.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import tomllib
from pathlib import Path

from lac.config import Config, ConfigError, make_config
from lac.core.errors import UserError
from lac.data.names import parse

SPEC_KEYS = {"name", "envs", "presets", "seeds", "set", "grid", "variants", "retries", "zoo_seed"}
RESERVED = {"env": "envs", "preset": "presets", "seed": "seeds"}


class SweepSpecError(UserError, ValueError):
    """A spec that cannot run; raised before any run starts."""


@dataclasses.dataclass(frozen=True)
class Cell:
    name: str
    config: dict  # a Config as a dict


# ---- spec ------------------------------------------------------------------------------------


def read_spec(path: str | os.PathLike[str]) -> tuple[dict, str]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SweepSpecError(f"cannot read sweep spec {path}: {e.strerror or e}") from e
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise SweepSpecError(f"{path} is not valid TOML: {e}") from e


def _list(spec: dict, key: str, kind: type, default: list | None = None) -> list:
    value = spec.get(key, default)
    if value is None:
        raise SweepSpecError(f"the spec needs {key!r} (a list)")
    if not isinstance(value, list):
        value = [value]
    if not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
        raise SweepSpecError(f"{key!r} must be a list of {kind.__name__}s, got {value!r}")
    return value


def _short_env(env: str) -> str:
    s = env.replace("-singletask", "").replace("-play", "").replace("-navigate", "")
    return re.sub(r"-v\d+$", "", s)


def _token(value: object) -> str:
    if isinstance(value, (list, tuple)):
        return "x".join(map(str, value))
    return re.sub(r"[^A-Za-z0-9.+-]", "_", str(value))


def expand(spec: dict) -> list[Cell]:
    """Every cell of the spec with its resolved config; all errors are raised here, before any run."""
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise SweepSpecError(f"unknown spec keys {sorted(unknown)}; a spec has {sorted(SPEC_KEYS)}")
    envs = _list(spec, "envs", str)
    presets = _list(spec, "presets", str, ["lac-s"])
    seeds = _list(spec, "seeds", int, [0])
    fixed, grid = spec.get("set", {}), spec.get("grid", {})
    if not isinstance(fixed, dict) or not isinstance(grid, dict):
        raise SweepSpecError("[set] and [grid] must be tables of Config fields")
    # [[variants]]: a list of override tables, each one configuration (a cross product cannot leave a corner
    # out, e.g. Table 3's three ablations without the full configuration); an empty table is the preset as is
    variants = spec.get("variants", [{}])
    if not isinstance(variants, list) or not variants or not all(isinstance(v, dict) for v in variants):
        raise SweepSpecError("[[variants]] must be a non-empty list of tables of Config fields")
    fields = {f.name for f in dataclasses.fields(Config)}
    for table, keys in (("set", fixed), ("grid", grid), *(("variants", v) for v in variants)):
        for k in keys:
            if k in RESERVED:
                raise SweepSpecError(f"[{table}] {k}: name it in the spec's {RESERVED[k]!r} list instead")
            if k not in fields:
                raise SweepSpecError(f"[{table}] {k}: not a Config field; fields are {', '.join(sorted(fields))}")
    for k, values in grid.items():
        if not isinstance(values, list) or not values:
            raise SweepSpecError(f"[grid] {k} must be a non-empty list of values, got {values!r}")
    for v in variants:
        if set(v) & set(grid):
            raise SweepSpecError(f"[[variants]] {v}: {sorted(set(v) & set(grid))} also in [grid]; name each field once")
    retries = spec.get("retries", 1)
    if not isinstance(retries, int) or isinstance(retries, bool) or retries < 0:
        raise SweepSpecError(f"retries must be an integer >= 0, got {retries!r}")
    # [zoo_seed]: which seed of a preset docs/sweeps/harvest.sh --zoo puts in the zoo (default 0), or false for none;
    # training ignores it
    zoo_seed = spec.get("zoo_seed", {})
    if not isinstance(zoo_seed, dict):
        raise SweepSpecError("[zoo_seed] must be a table of preset = seed (or false)")
    for preset, seed in zoo_seed.items():
        a_seed = isinstance(seed, int) and not isinstance(seed, bool) and seed in seeds
        if preset not in presets or not (a_seed or seed is False):
            raise SweepSpecError(
                f"[zoo_seed] {preset} = {seed!r}: name one of the spec's presets and one of its seeds (or false)"
            )

    own_data = "dataset" in fixed or "dataset" in grid  # envs are then only the runs' names
    for env in [] if own_data else envs:
        try:
            parse(env)
        except UserError as e:
            raise SweepSpecError(f"envs: {e}") from None
    combos = list(itertools.product(*grid.values())) if grid else [()]
    if not (envs and presets and seeds and combos):
        raise SweepSpecError(f"the cross product is empty (envs {envs}, presets {presets}, seeds {seeds}, grid {grid})")
    cells, seen = [], {}
    for env, preset, combo, variant, seed in itertools.product(envs, presets, combos, variants, seeds):
        over = {**dict(zip(grid, combo)), **variant}
        values = {**fixed, **over, "env": env, "seed": seed, "progress": False}
        if "actor_hidden" in values:
            values["actor_hidden"] = tuple(values["actor_hidden"])
        try:
            cfg = make_config(preset, **values)
        except (ConfigError, TypeError, ValueError) as e:
            raise SweepSpecError(f"cell env={env} preset={preset} {over} seed={seed}: {e}") from None
        name = "-".join([_short_env(env), preset] + [f"{k}{_token(v)}" for k, v in over.items()] + [f"s{seed}"])
        if name in seen:
            raise SweepSpecError(f"two cells are both named {name!r}; make the grid values distinct")
        seen[name] = True
        cells.append(Cell(name, json.loads(cfg.to_json())))
    return cells
